"""Devices and precision on the CPU: flags, autocast, the env boundary, checkpoints, bf16 training, the paper-size model on meta."""

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from test_rl import IMAGE, TINY
from transformers import AutoConfig, AutoModel, PreTrainedTokenizerFast, Qwen2Config

from hvla.agents.episodes import ExpertEpisodes
from hvla.configs import parse_config
from hvla.configs.bc_finetune import BCFinetuneConfig
from hvla.configs.evaluate import EvaluateConfig
from hvla.data import EpisodeWriter, RecordingConfig, Source, load_quantile_stats, open_training_dataset
from hvla.data.collection import collect, healthy_plan
from hvla.devices import OnDevice, autocast, cpu_copy, resolve_device
from hvla.evaluation import CheckpointAgent
from hvla.keys import ACTION_CHUNK_KEY, CAMERAS, HEALTH_KEY, INSTRUCTION_KEY, STATE_KEY, image_key
from hvla.modules import (
    NORMALIZED_CHUNK_KEY,
    ActionHeadConfig,
    ChunkedPolicy,
    HealthConditionedVLA,
    HealthVLAConfig,
)
from hvla.modules.action_head import BridgeAttentionActionHead
from hvla.modules.configs import PAPER_NUM_BLOCKS, PAPER_WIDTH
from hvla.modules.rl_heads import ChunkGaussian
from hvla.trainers import TRAINER_STATE, RefineConfig, TrainConfig, latest_checkpoint, train
from hvla.trainers.rl import RLHeads

CPU = torch.device("cpu")
NO_ACCELERATOR = not torch.cuda.is_available() and not torch.backends.mps.is_available()


def _policy() -> HealthConditionedVLA:
    torch.manual_seed(0)
    return HealthConditionedVLA(TINY).eval()


def _observation(batch: int = 2) -> TensorDict:
    generator = torch.Generator().manual_seed(1)
    images = {image_key(c): torch.randint(0, 256, (batch, 3, IMAGE, IMAGE), dtype=torch.uint8, generator=generator) for c in CAMERAS}
    observation = TensorDict(
        {**images, STATE_KEY: torch.rand(batch, 8, generator=generator), HEALTH_KEY: torch.rand(batch, 7, generator=generator)},
        [batch],
    )
    observation[INSTRUCTION_KEY] = "put the bowl on the plate"
    return observation


@pytest.fixture(scope="module")
def dataset_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("data") / "expert"
    with EpisodeWriter(RecordingConfig(root=root, image_size=(IMAGE, IMAGE))) as writer:
        collect(healthy_plan(1)[:2], writer, ExpertEpisodes(image_size=IMAGE), Source.SCRIPTED)
    return root


# -- flags -----------------------------------------------------------------------------------
def test_explicit_cpu_resolves_to_the_cpu():
    assert resolve_device("cpu") == CPU
    assert resolve_device(CPU) == CPU


@pytest.mark.skipif(not NO_ACCELERATOR, reason="auto picks the accelerator here")
def test_auto_resolves_to_the_cpu_without_an_accelerator():
    assert resolve_device("auto") == CPU


@pytest.mark.parametrize("spec", ["tpu", "gpu", "cuda:x", "CPU", "cuda:-1", ""])
def test_a_malformed_device_is_refused_naming_the_flag(spec):
    with pytest.raises(ValueError, match="--train.device must be auto, cpu, cuda, cuda:<index> or mps"):
        resolve_device(spec, "--train.device")


@pytest.mark.skipif(torch.cuda.device_count() > 7, reason="cuda:7 exists here")
def test_an_unavailable_device_stops_a_recipe_at_parse_time_naming_the_flag():
    with pytest.raises(SystemExit, match=r"--device cuda:7: (CUDA is not available|this machine has)"):
        parse_config(EvaluateConfig, ["--expert", "[aware]", "--device", "cuda:7"])
    with pytest.raises(SystemExit, match=r"--train.device cuda:7"):
        parse_config(BCFinetuneConfig, ["--train.device", "cuda:7"])


# -- autocast and the env boundary -------------------------------------------------------------
def test_fp32_changes_nothing_and_bf16_autocasts_the_forward_pass():
    policy = _policy()
    plain = policy(_observation())
    with autocast(CPU, "fp32"):
        assert not torch.is_autocast_enabled("cpu")
        fp32 = policy(_observation())
    assert torch.equal(plain[NORMALIZED_CHUNK_KEY], fp32[NORMALIZED_CHUNK_KEY])
    with autocast(CPU, "bf16"):
        bf16 = policy(_observation())
    assert bf16[NORMALIZED_CHUNK_KEY].dtype == torch.bfloat16
    assert torch.isfinite(bf16[ACTION_CHUNK_KEY]).all()


def test_on_device_moves_only_the_policy_keys_and_returns_float32():
    policy = _policy()
    reference = policy(_observation())[ACTION_CHUNK_KEY]
    observation = _observation()
    unrelated = torch.zeros(2, 5)
    observation["unrelated"] = unrelated
    assert torch.equal(OnDevice(policy, "cpu")(observation)[ACTION_CHUNK_KEY], reference)
    assert observation["unrelated"] is unrelated
    low = OnDevice(_policy(), "cpu", "bf16")(_observation())
    assert low[ACTION_CHUNK_KEY].dtype == low[NORMALIZED_CHUNK_KEY].dtype == torch.float32
    assert low[ACTION_CHUNK_KEY].device == CPU


def test_modules_move_whole_with_to():
    """Every tensor a module uses (normalisation statistics, masks, RoPE tables, the RL heads) follows ``.to``."""
    policy = _policy().to("meta")
    heads = RLHeads(RefineConfig.tiny(advantage="gae", shaping_coef=1.0), _policy()).to("meta")
    for module in (policy, heads):
        tensors = [*module.parameters(), *module.buffers()]
        assert tensors and all(t.is_meta for t in tensors)


def test_the_chunk_gaussian_stays_float32_under_bf16():
    loc, scale = ChunkGaussian()(torch.zeros(3, 8, 7, dtype=torch.bfloat16))
    assert loc.dtype == scale.dtype == torch.float32


# -- checkpoints and training --------------------------------------------------------------------
def test_a_checkpoint_saved_after_a_move_loads_on_the_device_asked_for(tmp_path):
    policy = _policy().to(resolve_device("cpu"))
    policy.save_pretrained(tmp_path)
    loaded = HealthConditionedVLA.from_pretrained(tmp_path, device="cpu")
    assert all(p.device == CPU for p in loaded.parameters())
    for name, value in policy.state_dict().items():
        assert torch.equal(loaded.state_dict()[name], value), name


def test_cpu_copy_keeps_the_structure():
    state = {"state": {0: {"exp_avg": torch.ones(2), "step": torch.tensor(3.0)}}, "param_groups": [{"lr": 0.1, "params": [0]}]}
    copied = cpu_copy(state)
    assert copied.keys() == state.keys() and copied["param_groups"] == state["param_groups"]
    assert torch.equal(copied["state"][0]["exp_avg"], state["state"][0]["exp_avg"])


def test_a_tiny_bc_run_trains_in_bf16_on_the_cpu_and_resumes_in_fp32(dataset_root, tmp_path):
    base = HealthConditionedVLA(HealthVLAConfig(**{**TINY.__dict__, "use_health": False}))
    base.set_normalization_stats(load_quantile_stats(dataset_root))
    dataset = open_training_dataset(dataset_root)
    settings = dict(batch_size=8, lr=3e-3, warmup_steps=2, num_workers=0, log_every=2, checkpoint_every=2)
    result = train(base, dataset, TrainConfig(steps=2, device="cpu", precision="bf16", **settings), tmp_path)
    assert torch.isfinite(torch.tensor(result.final_loss))
    assert all(p.dtype == torch.float32 for p in HealthConditionedVLA.from_pretrained(result.model_dir).parameters())
    state = torch.load(latest_checkpoint(tmp_path) / TRAINER_STATE, weights_only=False)
    assert all(v.device == CPU for s in state["optimizer"]["state"].values() for v in s.values())
    # Device and precision are free settings: the run goes on elsewhere.
    assert train(base, dataset, TrainConfig(steps=4, device="auto", precision="fp32", **settings), tmp_path).steps == 4


# -- evaluation ----------------------------------------------------------------------------------
def test_the_evaluation_agent_runs_on_its_device_and_names_it_in_its_identity(tmp_path):
    _policy().save_pretrained(tmp_path)
    cpu_fp32 = CheckpointAgent(tmp_path, "m", device="cpu")
    bf16 = CheckpointAgent(tmp_path, "m", device="cpu", precision="bf16")
    assert "device" not in cpu_fp32.identity()  # records played before devices existed keep their ids
    assert bf16.identity() == {**cpu_fp32.identity(), "device": "cpu", "precision": "bf16"}
    policy = bf16.build(env=None)
    assert isinstance(policy, ChunkedPolicy)
    observation = _observation()
    observation["is_init"] = torch.ones(2, 1, dtype=torch.bool)
    action = policy(observation)["action"]
    assert action.shape == (2, 7) and action.dtype == torch.float32
    with pytest.raises(ValueError, match="device must be"):
        CheckpointAgent(tmp_path, device="tpu")


# -- the paper-size model on the meta device -----------------------------------------------------
@pytest.fixture
def qwen2_config_dir(tmp_path, monkeypatch) -> Path:
    """Qwen2.5-0.5B's architecture (config only) and a stand-in tokenizer; the LLM is built from its config, without weights."""
    from tokenizers import Tokenizer, models, pre_tokenizers

    Qwen2Config(
        hidden_size=PAPER_WIDTH, intermediate_size=4864, num_hidden_layers=PAPER_NUM_BLOCKS, num_attention_heads=14,
        num_key_value_heads=2, vocab_size=151936, max_position_embeddings=32768, rope_theta=1e6, tie_word_embeddings=True,
        rms_norm_eps=1e-6,
    ).save_pretrained(tmp_path)
    tokenizer = Tokenizer(models.WordLevel({"[PAD]": 0, "[UNK]": 1}, unk_token="[UNK]"))
    tokenizer.pre_tokenizer = pre_tokenizers.Whitespace()
    PreTrainedTokenizerFast(tokenizer_object=tokenizer, pad_token="[PAD]", unk_token="[UNK]").save_pretrained(tmp_path)
    monkeypatch.setattr(
        AutoModel, "from_pretrained", lambda path, **kwargs: AutoModel.from_config(AutoConfig.from_pretrained(path), dtype=kwargs["dtype"])
    )
    return tmp_path


def test_the_paper_size_model_builds_on_the_meta_device(qwen2_config_dir):
    with torch.device("meta"):
        model = HealthConditionedVLA(HealthVLAConfig.paper(str(qwen2_config_dir)))
        head = BridgeAttentionActionHead(ActionHeadConfig.paper())
    tensors = [*model.parameters(), *model.buffers()]
    assert all(t.is_meta for t in tensors)  # nothing allocated
    backbone = model.stage("backbone")
    assert (backbone.width, backbone.num_layers) == (PAPER_WIDTH, PAPER_NUM_BLOCKS)
    groups = {name: sum(p.numel() for p in params) for name, params in model.parameter_groups().items()}
    assert groups["action_head"] == sum(p.numel() for p in head.parameters())
    assert sum(groups.values()) == sum(p.numel() for p in model.parameters())
    queries = backbone.config.num_action_queries
    chunk = model.stage("action_head")(
        torch.empty(2, PAPER_NUM_BLOCKS, 512, PAPER_WIDTH, device="meta"),
        torch.empty(2, PAPER_NUM_BLOCKS, queries, PAPER_WIDTH, device="meta"),
        torch.empty(2, PAPER_WIDTH, device="meta"),
    )
    assert chunk.shape == (2, 8, 7) and chunk.is_meta
