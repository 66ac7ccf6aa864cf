"""Upstream VLA-Adapter checkpoints: a tiny random one in upstream's layout and key names converts, loads,
and the loaded model computes what those weights compute in upstream's own formulation."""

import json
import math
import runpy
import shutil
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from tensordict import NonTensorStack, TensorDict

timm = pytest.importorskip("timm")
transformers = pytest.importorskip("transformers")

from safetensors.torch import load_file, save_file  # noqa: E402
from tokenizers.pre_tokenizers import ByteLevel  # noqa: E402
from transformers.models.qwen2 import Qwen2Tokenizer  # noqa: E402

from hvla.configs import parse_config  # noqa: E402
from hvla.configs.convert_vla_adapter import ConvertVLAAdapterConfig  # noqa: E402
from hvla.keys import ACTION_CHUNK_KEY  # noqa: E402
from hvla.modules import HealthConditionedVLA  # noqa: E402
from hvla.modules.configs import DINOSIGLIP_TIMM_MODELS, VLA_ADAPTER_PROMPT, HealthVLAConfig  # noqa: E402
from hvla.modules.upstream import LANGUAGE_MODEL_DIR, REPORT_FILE, convert_vla_adapter  # noqa: E402

RECIPE = Path(__file__).resolve().parents[1] / "recipes" / "convert_vla_adapter.py"
#: Tiny widths and depths of upstream's modules (same classes, same key structure).
VIT_OVERRIDES = {"embed_dim": 32, "depth": 3, "num_heads": 2}
IMAGE_SIZE, PATCHES = 28, 4
WIDTH, LAYERS, QUERIES, CHUNK, ACTION_DIM, STATE_DIM = 32, 2, 64, 8, 7, 8
#: Upstream's per-branch normalisation: ImageNet statistics for DINOv2, 0.5 for SigLIP.
BRANCH_STATISTICS = (((0.485, 0.456, 0.406), (0.229, 0.224, 0.225)), ((0.5, 0.5, 0.5), (0.5, 0.5, 0.5)))
STOP_TOKEN = 5
INSTRUCTIONS = ["Pick up the black bowl", "PUT the bowl on the plate next to the cookie box"]
STATISTICS = {
    "action": {
        "q01": [-0.5, -0.8, -0.9, -0.1, -0.2, -0.3, 0.0],
        "q99": [0.6, 0.7, 0.9, 0.1, 0.2, 0.3, 1.0],
        "mask": [True] * 6 + [False],
    },
    "proprio": {"q01": [-0.3, -0.2, 0.8, 2.0, -1.0, -0.5, 0.0, -0.04], "q99": [0.2, 0.3, 1.3, 3.2, 1.0, 0.5, 0.04, 0.0]},
}


def _randomized(module: torch.nn.Module, generator: torch.Generator) -> dict[str, torch.Tensor]:
    """Random values for every tensor (LayerScale, norms and gates included), so each one matters."""
    return {key: 0.3 * torch.randn(value.shape, generator=generator) for key, value in module.state_dict().items()}


def _linear(prefix: str, out_features: int, in_features: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    scale = 1 / math.sqrt(in_features)
    return {
        f"{prefix}.weight": scale * torch.randn(out_features, in_features, generator=generator),
        f"{prefix}.bias": 0.1 * torch.randn(out_features, generator=generator),
    }


def _norm(prefix: str, size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
    return {
        f"{prefix}.weight": 1 + 0.1 * torch.randn(size, generator=generator),
        f"{prefix}.bias": 0.1 * torch.randn(size, generator=generator),
    }


def _upstream_head(generator: torch.Generator) -> dict[str, torch.Tensor]:
    """``L1RegressionActionHead`` (Pro) state dict keys: ``model.`` + MLPResNet, FiLM included."""
    stem = ACTION_DIM * WIDTH
    tensors = {**_norm("model.layer_norm1", stem, generator), **_linear("model.fc1", WIDTH, stem, generator)}
    for index in range(LAYERS):
        block = f"model.mlp_resnet_blocks.{index}"
        tensors |= _norm(f"{block}.ffn.0", WIDTH, generator) | _linear(f"{block}.ffn.1", WIDTH, WIDTH, generator)
        for name in ("q_proj", "k_self", "v_self", "k_adapter", "v_adapter", "k_task", "v_task", "o_proj"):
            tensors |= _linear(f"{block}.{name}", WIDTH, WIDTH, generator)
        tensors[f"{block}.gating_factor"] = torch.randn(1, generator=generator)
        tensors |= _linear(f"{block}.film_gen.0", 2 * WIDTH, WIDTH, generator)
    return tensors | _norm("model.layer_norm2", WIDTH, generator) | _linear("model.fc2", ACTION_DIM, WIDTH, generator)


def write_upstream_checkpoint(directory: Path) -> None:
    """A tiny VLA-Adapter checkpoint directory as upstream saves one (bf16 VLM, DDP-prefixed head)."""
    generator = torch.Generator().manual_seed(0)
    vlm: dict[str, torch.Tensor] = {}
    for name, model_id in zip(("featurizer", "fused_featurizer"), DINOSIGLIP_TIMM_MODELS):
        vit = timm.create_model(model_id, pretrained=False, num_classes=0, img_size=IMAGE_SIZE, **VIT_OVERRIDES)
        for key, value in _randomized(vit, generator).items():
            vlm[f"vision_backbone.{name}.{key.replace('.gamma', '.scale_factor')}"] = value
    vision_width = 2 * VIT_OVERRIDES["embed_dim"]
    for prefix, (out_features, in_features) in {
        "fc1": (4 * vision_width, vision_width),
        "fc2": (WIDTH, 4 * vision_width),
        "fc3": (WIDTH, WIDTH),
    }.items():
        vlm |= _linear(f"projector.{prefix}", out_features, in_features, generator)
    text_config = transformers.Qwen2Config(
        vocab_size=300,
        hidden_size=WIDTH,
        intermediate_size=64,
        num_hidden_layers=LAYERS,
        num_attention_heads=4,
        num_key_value_heads=2,
        max_position_embeddings=512,
    )
    llm = transformers.Qwen2ForCausalLM(text_config)
    vlm |= {f"language_model.{key}": value for key, value in _randomized(llm, generator).items()}
    vlm["action_queries.weight"] = torch.randn(QUERIES, WIDTH, generator=generator)
    directory.mkdir(parents=True)
    save_file({key: value.to(torch.bfloat16).contiguous() for key, value in vlm.items()}, directory / "model.safetensors")
    config = {
        "model_type": "openvla",
        "architectures": ["OpenVLAForActionPrediction"],
        "use_fused_vision_backbone": True,
        "timm_model_ids": list(DINOSIGLIP_TIMM_MODELS),
        "image_sizes": [IMAGE_SIZE, IMAGE_SIZE],
        "timm_override_act_layers": [None, None],
        "text_config": text_config.to_dict(),
    }
    (directory / "config.json").write_text(json.dumps(config))
    torch.save({f"module.{k}": v for k, v in _upstream_head(generator).items()}, directory / "action_head--100_checkpoint.pt")
    proprio = _linear("fc1", WIDTH, STATE_DIM, generator) | _linear("fc2", WIDTH, WIDTH, generator)
    torch.save(proprio, directory / "proprio_projector--100_checkpoint.pt")
    (directory / "dataset_statistics.json").write_text(json.dumps({"libero_spatial_no_noops": STATISTICS}))
    vocab = {char: index for index, char in enumerate(sorted(ByteLevel.alphabet()))}
    vocab["<|endoftext|>"] = len(vocab)
    Qwen2Tokenizer(vocab=vocab, merges=[]).save_pretrained(directory)  # byte-level, no merges


@pytest.fixture(scope="module")
def upstream_dir(tmp_path_factory) -> Path:
    directory = tmp_path_factory.mktemp("upstream") / "LIBERO-Spatial-Pro"
    write_upstream_checkpoint(directory)
    return directory


@pytest.fixture(scope="module")
def converted_dir(upstream_dir, tmp_path_factory) -> Path:
    """Converted by the recipe, from its command line."""
    output = tmp_path_factory.mktemp("converted") / "model"
    config = parse_config(
        ConvertVLAAdapterConfig,
        ["--source", str(upstream_dir), "--output", str(output), "--vit_overrides", json.dumps(VIT_OVERRIDES)],
    )
    runpy.run_path(str(RECIPE))["main"](config)
    return output


def _upstream_tensors(directory: Path) -> dict[str, dict[str, torch.Tensor]]:
    head = torch.load(directory / "action_head--100_checkpoint.pt", weights_only=True)
    return {
        "vlm": {k: v.float() for k, v in load_file(directory / "model.safetensors").items()},
        "head": {k.removeprefix("module."): v for k, v in head.items()},
        "proprio": torch.load(directory / "proprio_projector--100_checkpoint.pt", weights_only=True),
    }


# -- upstream's computation, written from its modules' definitions -----------------------------------
def reference_vision(vlm: dict[str, torch.Tensor], cameras: list[torch.Tensor]) -> torch.Tensor:
    """PrismaticVisionBackbone + PrismaticProjector: per camera, each ViT's second-to-last block
    (``get_intermediate_layers``) on its own normalisation; patches concatenated; the fused MLP."""
    patches = []
    for image in cameras:
        features = []
        for (name, model_id), (mean, std) in zip(
            zip(("featurizer", "fused_featurizer"), DINOSIGLIP_TIMM_MODELS), BRANCH_STATISTICS
        ):
            vit = timm.create_model(model_id, pretrained=False, num_classes=0, img_size=IMAGE_SIZE, **VIT_OVERRIDES)
            prefix = f"vision_backbone.{name}."
            vit.load_state_dict(
                {k.removeprefix(prefix).replace(".scale_factor", ".gamma"): v for k, v in vlm.items() if k.startswith(prefix)}
            )
            pixels = (image - torch.tensor(mean).reshape(3, 1, 1)) / torch.tensor(std).reshape(3, 1, 1)
            features.append(vit.eval().get_intermediate_layers(pixels, n={len(vit.blocks) - 2})[0])
        patches.append(torch.cat(features, dim=2))
    x = torch.cat(patches, dim=1)
    for layer in ("fc1", "fc2"):
        x = F.gelu(F.linear(x, vlm[f"projector.{layer}.weight"], vlm[f"projector.{layer}.bias"]))
    return F.linear(x, vlm["projector.fc3.weight"], vlm["projector.fc3.bias"])


def reference_llm_features(upstream_dir: Path, vlm, vision: torch.Tensor, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
    """``predict_action``'s LLM pass for one element: [tok0 ; vision ; rest of prompt ; 64 queries ; stop],
    then per layer 1..L its vision positions and its query positions (index arithmetic as upstream's)."""
    text_config = json.loads((upstream_dir / "config.json").read_text())["text_config"]
    llm = transformers.Qwen2ForCausalLM(transformers.Qwen2Config(**text_config))
    llm.load_state_dict({k.removeprefix("language_model."): v for k, v in vlm.items() if k.startswith("language_model.")})
    input_ids = Qwen2Tokenizer.from_pretrained(upstream_dir)(VLA_ADAPTER_PROMPT.format(instruction=instruction.lower())).input_ids
    num_prompt_tokens, num_patches = len(input_ids) - 1, vision.shape[0]
    embed = llm.get_input_embeddings()
    sequence = torch.cat(
        [
            embed(torch.tensor(input_ids[:1])),
            vision,
            embed(torch.tensor(input_ids[1:])),
            vlm["action_queries.weight"],
            embed(torch.tensor([STOP_TOKEN])),
        ]
    )
    hidden = llm.eval()(inputs_embeds=sequence[None], output_hidden_states=True).hidden_states
    task, queries = [], []
    for item in hidden[1:]:  # head block i reads hidden_states[i + 1]
        item = item[0, 1:-1]  # without the first and the stop token
        task.append(item[:num_patches])
        queries.append(item[num_patches + num_prompt_tokens : num_patches + num_prompt_tokens + QUERIES])
    return torch.stack(task), torch.stack(queries)


def _rope(length: int, head_dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    inv_freq = 1.0 / (10000 ** (torch.arange(0, head_dim, 2).float() / head_dim))
    angles = torch.outer(torch.arange(length).float(), inv_freq)
    angles = torch.cat([angles, angles], dim=-1)
    return angles.cos(), angles.sin()


def _rotate(x: torch.Tensor) -> torch.Tensor:
    cos, sin = _rope(x.shape[-2], x.shape[-1])
    return x * cos + torch.stack((-x[..., 1::2], x[..., ::2]), dim=-1).reshape_as(x) * sin


def reference_head(head, task: torch.Tensor, queries: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    """MLPResNet with MLPResNetBlock_Pro blocks (8 heads) on one element's per-layer features -> [chunk, action dim]."""

    def linear(name, x):
        return F.linear(x, head[f"{name}.weight"], head[f"{name}.bias"])

    def heads(x):
        return x.reshape(x.shape[0], 8, -1).transpose(0, 1)

    x = torch.zeros(CHUNK, ACTION_DIM * WIDTH)
    x = F.relu(
        linear(
            "model.fc1", F.layer_norm(x, (ACTION_DIM * WIDTH,), head["model.layer_norm1.weight"], head["model.layer_norm1.bias"])
        )
    )
    for index in range(LAYERS):
        block = f"model.mlp_resnet_blocks.{index}"
        adapter = torch.cat([queries[index], proprio[None]])
        query, key_self = _rotate(heads(linear(f"{block}.q_proj", x))), _rotate(heads(linear(f"{block}.k_self", x)))
        key_adapter, key_task = (
            _rotate(heads(linear(f"{block}.k_adapter", adapter))),
            _rotate(heads(linear(f"{block}.k_task", task[index]))),
        )
        scores = torch.cat(
            [query @ key_self.mT, query @ key_adapter.mT, query @ key_task.mT * torch.tanh(head[f"{block}.gating_factor"])],
            dim=-1,
        ) / math.sqrt(WIDTH // 8)
        values = torch.cat(
            [heads(linear(f"{block}.{v}", s)) for v, s in (("v_self", x), ("v_adapter", adapter), ("v_task", task[index]))], dim=1
        )
        out = linear(f"{block}.o_proj", (scores.softmax(-1) @ values).transpose(0, 1).reshape(CHUNK, WIDTH))
        x = F.relu(
            linear(f"{block}.ffn.1", F.layer_norm(out + x, (WIDTH,), head[f"{block}.ffn.0.weight"], head[f"{block}.ffn.0.bias"]))
        )
    x = F.layer_norm(x, (WIDTH,), head["model.layer_norm2.weight"], head["model.layer_norm2.bias"])
    return linear("model.fc2", x)


def reference_actions(normalized: torch.Tensor) -> torch.Tensor:
    """Upstream's unnormalisation (gripper unmasked) and execution: gripper [0, 1] -> sign(2g - 1), inverted."""
    q01, q99 = torch.tensor(STATISTICS["action"]["q01"]), torch.tensor(STATISTICS["action"]["q99"])
    actions = 0.5 * (normalized + 1) * (q99 - q01 + 1e-8) + q01
    actions[..., -1] = -torch.sign(2 * normalized[..., -1] - 1)
    return actions


# -- tests -----------------------------------------------------------------------------------------------
def test_the_converted_model_computes_what_the_upstream_weights_compute(upstream_dir, converted_dir):
    upstream = _upstream_tensors(upstream_dir)
    model = HealthConditionedVLA.from_pretrained(converted_dir)
    backbone = model.stage("backbone")
    generator = torch.Generator().manual_seed(1)
    images = torch.randint(0, 256, (2, 2, 3, IMAGE_SIZE, IMAGE_SIZE), dtype=torch.uint8, generator=generator)
    state = torch.tensor(STATISTICS["proprio"]["q01"]) + torch.rand(2, STATE_DIM, generator=generator) * 0.5
    data = TensorDict(
        {
            "observation": {
                "image": {"agentview": images[0], "wrist": images[1]},
                "state": state,
                "health": torch.rand(2, 7, generator=generator),  # the zero-initialised projector adds nothing
            },
            "language_instruction": NonTensorStack(*INSTRUCTIONS),
        },
        batch_size=[2],
    )
    cameras = model.stage("augment_images")(images[0], images[1])  # eval: the centre crop upstream also takes
    with torch.no_grad():
        vision = reference_vision(upstream["vlm"], [image.float() for image in cameras])
        torch.testing.assert_close(backbone.vision_projector(backbone.vision(list(cameras))), vision, rtol=1e-4, atol=1e-5)
        task, queries = backbone(*cameras, INSTRUCTIONS)
        assert task.shape == (2, LAYERS, 2 * PATCHES, WIDTH) and queries.shape == (2, LAYERS, QUERIES, WIDTH)
        actions = model(data)[ACTION_CHUNK_KEY]
        for element, instruction in enumerate(INSTRUCTIONS):
            reference_task, reference_queries = reference_llm_features(
                upstream_dir, upstream["vlm"], vision[element], instruction
            )
            torch.testing.assert_close(task[element], reference_task, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(queries[element], reference_queries, rtol=1e-4, atol=1e-4)
            q01, q99 = torch.tensor(STATISTICS["proprio"]["q01"]), torch.tensor(STATISTICS["proprio"]["q99"])
            normalized_state = (2 * (state[element] - q01) / (q99 - q01 + 1e-8) - 1).clamp(-1, 1)
            proprio = upstream["proprio"]
            token = F.linear(
                F.gelu(F.linear(normalized_state, proprio["fc1.weight"], proprio["fc1.bias"])),
                proprio["fc2.weight"],
                proprio["fc2.bias"],
            )
            chunk = reference_head(upstream["head"], reference_task, reference_queries, token)
            torch.testing.assert_close(actions[element], reference_actions(chunk), rtol=1e-4, atol=1e-4)


def test_a_converted_checkpoint_moved_elsewhere_still_loads(converted_dir, tmp_path):
    """The converted config names its language model relative to the checkpoint directory."""
    assert json.loads((converted_dir / "config.json").read_text())["config"]["backbone"]["llm_path"] == "language_model"
    moved = tmp_path / "moved"
    shutil.copytree(converted_dir, moved)
    model = HealthConditionedVLA.from_pretrained(moved)
    assert Path(model.config.backbone.llm_path) == (moved / "language_model").resolve()


def test_every_upstream_key_is_used_or_refused_by_name(upstream_dir, converted_dir):
    report = json.loads((converted_dir / REPORT_FILE).read_text())
    upstream = _upstream_tensors(upstream_dir)
    files = {
        "model.safetensors": "vlm",
        "action_head--100_checkpoint.pt": "head",
        "proprio_projector--100_checkpoint.pt": "proprio",
    }
    for name, component in files.items():
        used, refused = report["used"].get(name, {}), report["refused"].get(name, {})
        assert not set(used) & set(refused)
        assert set(used) | set(refused) == set(upstream[component])
    refused = report["refused"]["model.safetensors"]
    assert "the action head reads hidden states" in refused["language_model.lm_head.weight"]
    assert "second-to-last block" in refused["vision_backbone.featurizer.blocks.2.ls1.scale_factor"]
    assert "second-to-last block" in refused["vision_backbone.fused_featurizer.attn_pool.latent"]
    assert "FiLM" in report["refused"]["action_head--100_checkpoint.pt"]["model.mlp_resnet_blocks.1.film_gen.0.weight"]
    used = report["used"]["model.safetensors"]
    assert (
        used["vision_backbone.featurizer.blocks.1.ls2.scale_factor"]
        == "module.backbone.module.vision.featurizer.blocks.1.ls2.gamma"
    )
    assert report["used"]["action_head--100_checkpoint.pt"]["model.fc1.weight"] == "module.action_head.module.stem_proj.weight"
    assert all(
        key.startswith(("module.health_projector.", "module.normalize_state.", "module.unnormalize_action."))
        for key in report["new"]
    )
    saved = load_file(converted_dir / LANGUAGE_MODEL_DIR / "model.safetensors")
    assert torch.equal(saved["model.embed_tokens.weight"].float(), upstream["vlm"]["language_model.model.embed_tokens.weight"])


@pytest.mark.parametrize(
    ("file", "key", "message"),
    [
        ("proprio_projector--100_checkpoint.pt", "fc3.weight", "unknown upstream keys"),
        ("action_head--100_checkpoint.pt", "module.model.mlp_resnet_blocks.0.k_proj.weight", "non-Pro head"),
        ("model.safetensors", "vision_backbone.featurizer.blocks.0.attn.extra_bias", "has no hvla entry"),
    ],
)
def test_a_checkpoint_with_an_unexpected_key_is_refused_naming_it(upstream_dir, tmp_path, file, key, message):
    source = tmp_path / "upstream"
    shutil.copytree(upstream_dir, source)
    if file.endswith(".safetensors"):
        tensors = load_file(source / file)
        save_file({**tensors, key: torch.zeros(WIDTH, dtype=torch.bfloat16)}, source / file)
    else:
        torch.save({**torch.load(source / file, weights_only=True), key: torch.zeros(WIDTH, WIDTH)}, source / file)
    with pytest.raises(ValueError, match=message) as error:
        convert_vla_adapter(source, tmp_path / "out", vit_overrides=VIT_OVERRIDES)
    assert key.removeprefix("module.") in str(error.value)
    assert not (tmp_path / "out" / "config.json").exists()


def test_the_gripper_convention_maps_to_the_env_and_back():
    policy = HealthConditionedVLA(HealthVLAConfig(gripper_open_close=(1.0, 0.0)))
    chunk = torch.zeros(3, CHUNK, ACTION_DIM)
    chunk[..., -1] = torch.tensor([1.0, 0.0, 0.25])[:, None]  # open, close, in between
    env = policy.stage("unnormalize_action")(chunk)
    assert env[:, 0, -1].tolist() == [-1.0, 1.0, 0.5]
    torch.testing.assert_close(policy.normalize_action(env), chunk)
    binarized = HealthConditionedVLA(HealthVLAConfig(gripper_open_close=(1.0, 0.0), binarize_gripper=True))
    assert binarized.stage("unnormalize_action")(chunk)[:, 0, -1].tolist() == [-1.0, 1.0, 1.0]
    with pytest.raises(ValueError, match="unnormalized_action_dims"):
        HealthVLAConfig(gripper_open_close=(1.0, 0.0), unnormalized_action_dims=())
