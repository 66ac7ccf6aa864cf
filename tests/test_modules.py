"""Tests of hvla.modules: parameter counts, zero-init equivalence, normalisation, fine-tuning,
checkpoints, the Qwen2 backbone from a local tiny checkpoint, and rollouts in a mock env."""

import dataclasses
import json
import os
import threading

import numpy as np
import pytest
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, InitTracker, MultiAction, TransformedEnv
from torchrl.modules.tensordict_module.actors import MultiStepActorWrapper

from hvla.keys import ACTION_CHUNK_KEY, CHUNK_SIZE, HEALTH_KEY
from hvla.modules import (
    NORMALIZED_CHUNK_KEY,
    ActionHeadConfig,
    BoundsQ99Normalizer,
    BridgeAttentionActionHead,
    BridgeAttentionBlock,
    CompactBackboneConfig,
    HealthConditionedVLA,
    HealthProjector,
    HealthResidual,
    HealthVLAConfig,
    Qwen2BackboneConfig,
    validate_health_batch,
)
from hvla.modules.action_head import RotaryEmbedding, apply_rotary
from hvla.modules.projectors import weakness_hat_features

IMAGE_SIZE = 32
INSTRUCTIONS = ("pick up the black bowl", "put the bowl on the plate", "open the drawer")


def tiny_config(use_health: bool = True) -> HealthVLAConfig:
    return HealthVLAConfig(
        backbone=CompactBackboneConfig(
            width=32, num_layers=2, num_heads=2, image_size=IMAGE_SIZE, patch_size=16, vocab_size=64,
            max_instruction_tokens=8,
        ),
        head=ActionHeadConfig(width=32, num_blocks=2),
        use_health=use_health,
        health_hidden_dim=16,
    )


def tiny_policy(use_health: bool = True, seed: int = 0) -> HealthConditionedVLA:
    torch.manual_seed(seed)
    return HealthConditionedVLA(tiny_config(use_health)).eval()


def observation(batch: int, image_size: int = IMAGE_SIZE, seed: int = 0) -> TensorDict:
    generator = torch.Generator().manual_seed(seed)
    images = torch.randint(0, 256, (2, batch, 3, image_size, image_size), dtype=torch.uint8, generator=generator)
    return TensorDict(
        {
            "observation": {
                "image": {"agentview": images[0], "wrist": images[1]},
                "state": torch.randn(batch, 8, generator=generator),
                "health": torch.rand(batch, 7, generator=generator),
            },
            "language_instruction": NonTensorStack(*(INSTRUCTIONS[i % 3] for i in range(batch))),
        },
        batch_size=[batch],
    )


def stats(state_low: float = -2.0, state_high: float = 3.0) -> dict:
    """LeRobot-style dataset stats; action dim 2 is degenerate (q01 == q99)."""
    return {
        "observation.state": {"q01": np.full(8, state_low), "q99": np.full(8, state_high), "mean": np.zeros(8)},
        "action": {
            "q01": np.array([-0.5, -1.0, 0.2, -0.1, -0.2, -0.3, -1.0]),
            "q99": np.array([0.5, 2.0, 0.2, 0.1, 0.2, 0.3, 1.0]),
        },
        "observation.image.agentview": {"mean": np.zeros(3)},
    }


# -- parameter counts ---------------------------------------------------------------------------
def test_health_projector_has_paper_size_and_starts_at_zero():
    projector = HealthProjector(hidden_dim=896, width=896)
    assert sum(p.numel() for p in projector.parameters()) == 810_880
    health = torch.rand(4, 7)
    assert torch.equal(projector.project(health), torch.zeros(4, 896))


def test_paper_head_parameter_count_on_meta_device():
    config = ActionHeadConfig.paper()
    with torch.device("meta"):
        head = BridgeAttentionActionHead(config)
    d, blocks, actions = config.width, config.num_blocks, config.action_dim
    stem = 2 * actions * d + actions * d * d + d
    per_block = 9 * d * d + 11 * d + 1
    output = 2 * d + actions * d + actions
    count = sum(p.numel() for p in head.parameters())
    assert count == stem + blocks * per_block + output == 179_286_047
    assert len(head.blocks) == 24


def test_paper_size_finetuning_trains_projector_and_queries_only():
    # A width-896 compact backbone stands in for Qwen2.5-0.5B: the trainable set does not depend on it.
    config = HealthVLAConfig(
        backbone=CompactBackboneConfig(width=896, num_layers=24, num_heads=8),
        head=ActionHeadConfig.paper(),
        health_hidden_dim=896,
    )
    with torch.device("meta"):
        policy = HealthConditionedVLA(config)
    names, count = policy.set_trainable()
    assert count == 810_880 + 64 * 896 == 868_224
    assert all(".health_projector." in n or ".action_queries." in n for n in names)


# -- forward pass -------------------------------------------------------------------------------
def test_forward_writes_chunks_only_for_any_batch_shape():
    policy = tiny_policy()
    data = observation(3)
    out = policy(data)
    assert out[ACTION_CHUNK_KEY].shape == (3, CHUNK_SIZE, 7)
    assert out[NORMALIZED_CHUNK_KEY].shape == (3, CHUNK_SIZE, 7)
    assert "policy_features" not in out.keys()
    assert HEALTH_KEY in policy.in_keys and HEALTH_KEY not in tiny_policy(use_health=False).in_keys

    single = data[1].clone()
    single["language_instruction"] = NonTensorData(INSTRUCTIONS[1])
    alone = policy(single)[ACTION_CHUNK_KEY]
    assert alone.shape == (CHUNK_SIZE, 7)
    torch.testing.assert_close(alone, out[ACTION_CHUNK_KEY][1], rtol=1e-5, atol=1e-5)

    grid = policy(data.reshape(3, 1).clone())[ACTION_CHUNK_KEY]
    assert grid.shape == (3, 1, CHUNK_SIZE, 7)
    torch.testing.assert_close(grid[:, 0], out[ACTION_CHUNK_KEY], rtol=1e-5, atol=1e-5)

    as_list = data.exclude("language_instruction").to_dict()
    as_list = TensorDict({**as_list, "language_instruction": list(INSTRUCTIONS)}, batch_size=[3])
    torch.testing.assert_close(policy(as_list)[ACTION_CHUNK_KEY], out[ACTION_CHUNK_KEY], rtol=1e-5, atol=1e-5)


def test_instruction_changes_the_prediction():
    policy = tiny_policy()
    data = observation(2)
    other = data.clone()
    other["language_instruction"] = NonTensorStack("close the top drawer", "turn on the stove")
    assert not torch.allclose(policy(data)[NORMALIZED_CHUNK_KEY], policy(other)[NORMALIZED_CHUNK_KEY])


def test_head_reads_every_backbone_layer_up_to_the_last():
    policy = tiny_policy()
    data = observation(2)
    before = policy(data.clone())[NORMALIZED_CHUNK_KEY]
    with torch.no_grad():  # layer L's output feeds head block L-1 (the embeddings feed none)
        policy.stage("backbone").layers[-1].linear2.weight.normal_()
    assert not torch.allclose(policy(data.clone())[NORMALIZED_CHUNK_KEY], before)


def test_wrong_image_size_and_incompatible_head_raise():
    with pytest.raises(ValueError, match=r"agentview image must be \[\.\.\., 3, 32, 32\]"):
        tiny_policy()(observation(1, image_size=64))
    config = tiny_config()
    config.head = ActionHeadConfig(width=32, num_blocks=3)
    with pytest.raises(ValueError, match="does not fit the backbone"):
        HealthConditionedVLA(config)


# -- health conditioning ------------------------------------------------------------------------
def test_zero_init_conditioned_equals_health_blind_until_w2_moves():
    conditioned = tiny_policy(use_health=True)
    blind = tiny_policy(use_health=False, seed=1)
    shared = {k: v for k, v in conditioned.state_dict().items() if ".health_projector." not in k}
    blind.load_state_dict(shared)  # strict: the twin is exactly the model minus the projector
    data = observation(4)
    expected = blind(data.clone())[NORMALIZED_CHUNK_KEY]
    assert torch.equal(conditioned(data.clone())[NORMALIZED_CHUNK_KEY], expected)

    with torch.no_grad():
        conditioned.stage("health_projector").fc2.weight.normal_(std=0.5)
    perturbed = conditioned(data.clone())[NORMALIZED_CHUNK_KEY]
    assert not torch.allclose(perturbed, expected)
    degraded = data.clone()
    degraded[HEALTH_KEY][:, 3] = 0.1
    assert not torch.allclose(conditioned(degraded)[NORMALIZED_CHUNK_KEY], perturbed)


def test_healthy_anchored_projector_keeps_healthy_input_exactly():
    torch.manual_seed(0)
    conditioned = HealthConditionedVLA(dataclasses.replace(tiny_config(), healthy_anchored=True)).eval()
    blind = tiny_policy(use_health=False, seed=1)
    blind.load_state_dict({k: v for k, v in conditioned.state_dict().items() if ".health_projector." not in k})
    with torch.no_grad():
        for parameter in conditioned.stage("health_projector").parameters():
            parameter.normal_(std=0.5)  # as if trained
    data = observation(4)
    data[HEALTH_KEY][:] = 1.0
    assert torch.equal(conditioned(data.clone())[NORMALIZED_CHUNK_KEY], blind(data.clone())[NORMALIZED_CHUNK_KEY])
    degraded = data.clone()
    degraded[HEALTH_KEY][:, 3] = 0.1
    assert not torch.allclose(conditioned(degraded)[NORMALIZED_CHUNK_KEY], blind(degraded.clone())[NORMALIZED_CHUNK_KEY])


def test_weakness_hat_features_interpolate_between_knots():
    health = torch.tensor([1.0, 0.9, 0.5, 0.1, 0.0, 0.75, 0.3])
    features = weakness_hat_features(health, knots=5).reshape(7, 5)
    torch.testing.assert_close(features.sum(-1), torch.ones(7))  # a partition of unity
    torch.testing.assert_close(features[0], torch.tensor([1.0, 0, 0, 0, 0]))  # healthy: the first knot
    torch.testing.assert_close(features[1], torch.tensor([0.6, 0.4, 0, 0, 0]))  # w = 0.1
    torch.testing.assert_close(features[3], torch.tensor([0, 0, 0, 0.4, 0.6]))  # w = 0.9
    torch.testing.assert_close(features[4], torch.tensor([0, 0, 0, 0, 1.0]))  # locked
    # The features of a weakness are the linear interpolation of its neighbouring knots' features.
    torch.testing.assert_close(features[6], 0.2 * features[2] + 0.8 * weakness_hat_features(torch.tensor([0.25]), 5))  # w = 0.7


def test_health_residual_starts_at_zero_and_keeps_healthy_chunks_exactly():
    torch.manual_seed(0)
    conditioned = HealthConditionedVLA(dataclasses.replace(tiny_config(), health_residual=True)).eval()
    blind = tiny_policy(use_health=False, seed=1)
    blind.load_state_dict({k: v for k, v in conditioned.state_dict().items() if ".health_" not in k})
    data = observation(4)
    data[HEALTH_KEY][:, 5] = 0.4
    assert torch.equal(conditioned(data.clone())[NORMALIZED_CHUNK_KEY], blind(data.clone())[NORMALIZED_CHUNK_KEY])
    with torch.no_grad():
        for parameter in conditioned.stage("health_residual").parameters():
            parameter.normal_(std=2.0)  # as if trained
    degraded = conditioned(data.clone())[NORMALIZED_CHUNK_KEY]
    assert not torch.allclose(degraded, blind(data.clone())[NORMALIZED_CHUNK_KEY])
    assert degraded.abs().max() > 1  # beyond the range the head was trained in
    healthy = data.clone()
    healthy[HEALTH_KEY][:] = 1.0
    assert torch.equal(conditioned(healthy.clone())[NORMALIZED_CHUNK_KEY], blind(healthy.clone())[NORMALIZED_CHUNK_KEY])
    assert "health_residual" in conditioned.parameter_groups()
    # docs/policy.md's count at the shipped width: Linear(C A + d + 7 knots, hidden) + Linear(hidden, C A).
    shipped = HealthResidual(chunk_size=8, action_dim=7, token_width=128, hidden_dim=128)
    assert sum(p.numel() for p in shipped.parameters()) == (56 + 128 + 7 * 5) * 128 + 128 + 128 * 56 + 56 == 35_384
    with pytest.raises(ValueError, match="health_residual needs use_health=True"):
        dataclasses.replace(tiny_config(use_health=False), health_residual=True)


@pytest.mark.parametrize(
    ("health", "message"),
    [
        (torch.ones(2, 6), "last dim 7"),
        (torch.tensor([[1.0] * 6 + [float("nan")]]), r"health\[0\] must be finite"),
        (
            torch.tensor([[1.0] * 7, [1.0, 1.0, 1.5, 1.0, 1.0, 1.0, -0.2]]),
            r"health\[1\] must lie in \[0, 1\].*'J2': 1.5.*'J6': -0.2",
        ),
        (torch.ones(2, 7, dtype=torch.long), "floating-point"),
    ],
)
def test_bad_health_raises_value_error_naming_the_problem(health, message):
    with pytest.raises(ValueError, match=message):
        validate_health_batch(health)
    data = observation(health.shape[0])
    data.set(HEALTH_KEY, health)
    with pytest.raises(ValueError, match=message):
        tiny_policy()(data)


# -- action head mechanics ----------------------------------------------------------------------
def test_task_gate_at_zero_makes_task_attention_uniform():
    torch.manual_seed(0)
    block = BridgeAttentionBlock(width=16, num_heads=2)
    rope = RotaryEmbedding(8, 10000.0)
    x, adapter, task = torch.randn(2, 4, 16), torch.randn(2, 5, 16), torch.randn(2, 6, 16)
    tables = (rope.table(4, x.dtype), rope.table(5, x.dtype), rope.table(6, x.dtype))
    before = block(x, adapter, task, tables)
    with torch.no_grad():
        block.k_task.weight.normal_()  # task keys only enter through logits scaled by tanh(0) = 0
    assert torch.allclose(block(x, adapter, task, tables), before, atol=1e-6)
    with torch.no_grad():
        block.gating_factor.fill_(1.0)
    assert not torch.allclose(block(x, adapter, task, tables), before, atol=1e-4)


def test_rotary_is_identity_at_position_zero_and_makes_task_and_adapter_order_matter():
    rope = RotaryEmbedding(8, 10000.0)
    x = torch.randn(3, 8)
    assert torch.allclose(apply_rotary(x[:1], rope.table(1, x.dtype)), x[:1])  # position 0 is the identity
    assert not torch.allclose(apply_rotary(x, rope.table(3, x.dtype))[1:], x[1:])

    torch.manual_seed(0)
    head = BridgeAttentionActionHead(ActionHeadConfig(width=16, num_blocks=2)).eval()
    with torch.no_grad():
        for block in head.blocks:
            block.gating_factor.fill_(1.0)
    task, queries, proprio = torch.randn(1, 2, 6, 16), torch.randn(1, 2, 5, 16), torch.randn(1, 16)
    reference = head(task, queries, proprio)
    flipped_task = head(task.flip(2), queries, proprio)
    flipped_queries = head(task, queries.flip(2), proprio)
    assert not torch.allclose(flipped_task, reference, atol=1e-5)
    assert not torch.allclose(flipped_queries, reference, atol=1e-5)
    with pytest.raises(ValueError, match="2 blocks but got features of 3"):
        head(torch.randn(1, 3, 6, 16), torch.randn(1, 3, 5, 16), proprio)


def test_stem_noise_only_in_training_mode():
    torch.manual_seed(0)
    head = BridgeAttentionActionHead(ActionHeadConfig(width=16, num_blocks=1))
    inputs = (torch.randn(2, 1, 6, 16), torch.randn(2, 1, 5, 16), torch.randn(2, 16))
    head.eval()
    assert torch.equal(head(*inputs), head(*inputs))
    head.train()
    assert not torch.allclose(head(*inputs), head(*inputs))


# -- normalisation ------------------------------------------------------------------------------
def test_bounds_q99_round_trip_keeps_gripper_and_degenerate_dims():
    normalizer = BoundsQ99Normalizer(7, unnormalized_dims=(6,))
    dataset = stats()["action"]
    normalizer.set_statistics(dataset["q01"], dataset["q99"], "action")
    low, high = torch.tensor(dataset["q01"]).float(), torch.tensor(dataset["q99"]).float()
    actions = low + torch.rand(50, 7) * (high - low)
    actions[:, 6] = torch.tensor([-1.0, 1.0]).repeat(25)  # gripper: -1 open, +1 close
    normalized = normalizer.normalize(actions)
    assert normalized.abs().max() <= 1
    assert torch.equal(normalized[:, 6], actions[:, 6])
    assert torch.equal(normalized[:, 2], torch.zeros(50))  # q01 == q99 maps to 0
    restored = normalizer.unnormalize(normalized)
    torch.testing.assert_close(restored, actions, rtol=0, atol=1e-5)
    torch.testing.assert_close(normalizer.normalize(low), torch.tensor([-1.0, -1, 0, -1, -1, -1, -1]))
    outside = normalizer.normalize(high + 10)
    assert torch.equal(outside[:5].abs(), torch.tensor([1.0, 1, 0, 1, 1]))  # clipped


def test_policy_normalisation_stats_from_dataset_dict():
    policy = tiny_policy()
    policy.set_normalization_stats(stats())
    data = observation(2)
    out = policy(data)
    chunk, normalized = out[ACTION_CHUNK_KEY], out[NORMALIZED_CHUNK_KEY]
    assert torch.equal(chunk, policy.stage("unnormalize_action")(normalized))
    assert torch.equal(chunk[..., 6], normalized[..., 6])  # gripper in env convention end to end
    kept = [0, 1, 3, 4, 5, 6]  # dim 2 is degenerate: any prediction unnormalises to q01
    torch.testing.assert_close(policy.normalize_action(chunk)[..., kept], normalized.clamp(-1, 1)[..., kept],
                               atol=1e-5, rtol=0)
    state = policy.normalization_stats()["observation.state"]
    assert torch.equal(state["q01"], torch.full((8,), -2.0)) and torch.equal(state["q99"], torch.full((8,), 3.0))
    with pytest.raises(KeyError, match="'action'"):
        policy.set_normalization_stats({"observation.state": stats()["observation.state"]})
    with pytest.raises(ValueError, match=r"observation.state.q01 must have shape \(8,\)"):
        policy.set_normalization_stats({**stats(), "observation.state": {"q01": np.zeros(7), "q99": np.ones(7)}})


# -- fine-tuning --------------------------------------------------------------------------------
def test_finetuning_gradients_reach_only_projector_and_queries():
    policy = tiny_policy()
    groups = policy.parameter_groups()
    grouped = [id(p) for params in groups.values() for p in params]
    assert sorted(grouped) == sorted(id(p) for p in policy.parameters())  # a partition
    names, count = policy.set_trainable()
    assert count == sum(p.numel() for p in groups["health_projector"] + groups["action_queries"])
    assert names and all(".health_projector." in n or ".action_queries." in n for n in names)

    out = policy(observation(2))
    out[NORMALIZED_CHUNK_KEY].abs().mean().backward()
    for name, parameter in policy.named_parameters():
        if name in names:
            assert parameter.grad is not None, name
        else:
            assert parameter.grad is None, name
    queries = policy.stage("backbone").action_queries.weight
    assert queries.grad.abs().sum() > 0  # through the frozen backbone
    assert policy.stage("health_projector").fc2.weight.grad.abs().sum() > 0

    names, _ = policy.set_trainable(["action_head"])
    assert all(".action_head." in n for n in names)
    with pytest.raises(ValueError, match=r"unknown parameter group\(s\) \['health_projector'\]"):
        tiny_policy(use_health=False).set_trainable()


# -- checkpoints --------------------------------------------------------------------------------
def test_save_load_round_trip(tmp_path):
    policy = tiny_policy()
    policy.set_normalization_stats(stats())
    with torch.no_grad():
        policy.stage("health_projector").fc2.weight.normal_()
    policy.save_pretrained(tmp_path)
    first = sorted(path.read_bytes() for path in tmp_path.iterdir())
    policy.save_pretrained(tmp_path)  # the same weights: the same files (a checksum identifies them)
    assert sorted(path.read_bytes() for path in tmp_path.iterdir()) == first
    with torch.no_grad():
        policy.stage("health_projector").fc2.bias.add_(1.0)
    policy.save_pretrained(tmp_path)  # other weights: another file, which replaces the old one
    weights = list(tmp_path.glob("model-*.safetensors"))
    assert len(weights) == 1 and weights[0].read_bytes() not in first
    loaded = HealthConditionedVLA.from_pretrained(tmp_path)
    assert not loaded.training and loaded.config == policy.config
    data = observation(3)
    assert torch.equal(loaded(data.clone())[ACTION_CHUNK_KEY], policy(data.clone())[ACTION_CHUNK_KEY])
    assert torch.equal(loaded.normalization_stats()["action"]["q99"], policy.normalization_stats()["action"]["q99"])


def _edit_config(directory, edit):
    path = directory / "config.json"
    manifest = json.loads(path.read_text())
    edit(manifest["config"])
    path.write_text(json.dumps(manifest))


@pytest.mark.parametrize(
    ("edit", "error", "message"),
    [
        (lambda c: c["head"].update(width=48) or c["backbone"].update(width=48), ValueError,
         r"shape mismatch \[.*checkpoint \(.*32.*\) vs model \(.*48"),
        (lambda c: c.update(use_health=False), ValueError, r"unexpected keys \[.*health_projector"),
        (lambda c: c.update(health_hidden_dim=8), ValueError, r"shape mismatch \[module.health_projector.module.fc1"),
        (lambda c: c["backbone"].update(num_layers=3) or c["head"].update(num_blocks=3), ValueError,
         r"missing keys \[module.action_head.module.blocks.2\..*33 in all"),
        (lambda c: c["head"].update(dropout=0.1), ValueError, r"config.head: unknown field\(s\) \['dropout'\]"),
        (lambda c: c["backbone"].update(type="llama"), ValueError, "'type' must be one of"),
        (lambda c: c["head"].update(width="32"), ValueError, r"config.head.width: expected int"),
        (lambda c: c["backbone"].update(type="qwen2"), ValueError, r"config.backbone: unknown field"),
    ],
)
def test_mismatched_checkpoint_fails_naming_the_mismatch(tmp_path, edit, error, message):
    tiny_policy().save_pretrained(tmp_path)
    _edit_config(tmp_path, edit)
    with pytest.raises(error, match=message):
        HealthConditionedVLA.from_pretrained(tmp_path)


def test_missing_weights_file_is_named(tmp_path):
    tiny_policy().save_pretrained(tmp_path)
    for weights in tmp_path.glob("model-*.safetensors"):
        weights.unlink()
    with pytest.raises(FileNotFoundError, match=r"names weights model-.*\.safetensors"):
        HealthConditionedVLA.from_pretrained(tmp_path)


@pytest.mark.parametrize("failing_step", ["weights write", "weights rename", "config rename"])
def test_interrupted_save_keeps_the_previous_checkpoint(tmp_path, monkeypatch, failing_step):
    import hvla.modules.policy as policy_module

    old = tiny_policy(seed=0)
    old.save_pretrained(tmp_path)
    data = observation(2)
    expected = old(data.clone())[ACTION_CHUNK_KEY]
    real_replace = policy_module.os.replace

    def interrupt(*args):
        raise KeyboardInterrupt

    def crash_on_rename_to(suffix):
        def replace(source, target):
            if str(target).endswith(suffix):
                raise KeyboardInterrupt
            real_replace(source, target)

        return replace

    if failing_step == "weights write":  # the temp file holds the bytes, not yet flushed
        monkeypatch.setattr(policy_module.os, "fsync", interrupt)
    else:
        suffix = ".safetensors" if failing_step == "weights rename" else "config.json"
        monkeypatch.setattr(policy_module.os, "replace", crash_on_rename_to(suffix))
    with pytest.raises(KeyboardInterrupt):
        tiny_policy(seed=1).save_pretrained(tmp_path)
    monkeypatch.undo()

    assert not list(tmp_path.glob(".*tmp*"))
    assert torch.equal(HealthConditionedVLA.from_pretrained(tmp_path)(data)[ACTION_CHUNK_KEY], expected)


def test_checkpoint_files_get_the_usual_mode(tmp_path):
    previous = os.umask(0o027)
    try:
        tiny_policy().save_pretrained(tmp_path)
    finally:
        os.umask(previous)
    modes = {path.name: path.stat().st_mode & 0o777 for path in tmp_path.iterdir()}
    assert set(modes.values()) == {0o640}, modes  # 0666 less the umask, weights and config alike


@pytest.mark.parametrize("damage", ["flip a byte", "truncate"])
def test_corrupt_weights_fail_naming_the_file(tmp_path, damage):
    tiny_policy().save_pretrained(tmp_path)
    weights = next(tmp_path.glob("model-*.safetensors"))
    data = bytearray(weights.read_bytes())
    if damage == "flip a byte":
        data[len(data) // 2] ^= 0x01
    else:
        del data[len(data) // 2 :]
    weights.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=rf"{weights.name} is corrupt"):
        HealthConditionedVLA.from_pretrained(tmp_path)


def test_a_load_racing_saves_gets_one_checkpoint_whole(tmp_path):
    policies = [tiny_policy(seed=0), tiny_policy(seed=1)]
    probe = "module.proprio_projector.module.fc1.weight"
    expected = [p.state_dict()[probe] for p in policies]
    policies[0].save_pretrained(tmp_path)
    stop = threading.Event()

    def keep_saving() -> None:
        for index in range(10_000):
            if stop.is_set():
                return
            policies[index % 2].save_pretrained(tmp_path)

    saver = threading.Thread(target=keep_saving)
    saver.start()
    try:
        for _ in range(100):
            loaded = HealthConditionedVLA.from_pretrained(tmp_path).state_dict()[probe]
            assert any(torch.equal(loaded, weights) for weights in expected)
    finally:
        stop.set()
        saver.join()


# -- Qwen2 backbone from a local checkpoint -----------------------------------------------------
@pytest.fixture(scope="module")
def tiny_qwen_dir(tmp_path_factory):
    transformers = pytest.importorskip("transformers")
    from tokenizers.pre_tokenizers import ByteLevel
    from transformers.models.qwen2 import Qwen2Tokenizer

    directory = tmp_path_factory.mktemp("tiny_qwen2")
    torch.manual_seed(0)
    config = transformers.Qwen2Config(
        vocab_size=300, hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=256,
    )
    transformers.Qwen2ForCausalLM(config).save_pretrained(directory)
    vocab = {char: index for index, char in enumerate(sorted(ByteLevel.alphabet()))}
    vocab["<|endoftext|>"] = len(vocab)
    Qwen2Tokenizer(vocab=vocab, merges=[]).save_pretrained(directory)  # byte-level, no merges
    return directory


def qwen_config(llm_path) -> HealthVLAConfig:
    return HealthVLAConfig(
        backbone=Qwen2BackboneConfig(
            llm_path=str(llm_path), image_size=28, patch_size=14, vision_width=16, max_instruction_tokens=96
        ),
        head=ActionHeadConfig(width=32, num_blocks=2),
        health_hidden_dim=16,
    )


def test_qwen2_backbone_loads_local_checkpoint_and_runs(tiny_qwen_dir, tmp_path):
    from safetensors.torch import load_file

    torch.manual_seed(0)
    policy = HealthConditionedVLA(qwen_config(tiny_qwen_dir)).eval()
    backbone = policy.stage("backbone")
    saved = load_file(tiny_qwen_dir / "model.safetensors")
    assert torch.equal(backbone.language_model.embed_tokens.weight, saved["model.embed_tokens.weight"])
    assert torch.equal(backbone.language_model.layers[1].mlp.up_proj.weight, saved["model.layers.1.mlp.up_proj.weight"])

    data = observation(2, image_size=28)
    data["language_instruction"] = NonTensorStack("pick", "pick up the black bowl next to the plate")
    task, queries = backbone(data["observation", "image", "agentview"], data["observation", "image", "wrist"],
                             ["pick", "pick up the black bowl next to the plate"])
    assert task.shape == (2, 2, 8, 32) and queries.shape == (2, 2, 64, 32)
    out = policy(data.clone())
    assert out[ACTION_CHUNK_KEY].shape == (2, CHUNK_SIZE, 7)
    single = data[0].clone()
    single["language_instruction"] = NonTensorData("pick")
    torch.testing.assert_close(policy(single)[ACTION_CHUNK_KEY], out[ACTION_CHUNK_KEY][0], rtol=1e-4, atol=1e-5)

    names, _ = policy.set_trainable()
    policy(data.clone())[NORMALIZED_CHUNK_KEY].sum().backward()
    assert backbone.action_queries.weight.grad.abs().sum() > 0  # through the frozen LLM
    assert all(p.grad is None for p in backbone.language_model.parameters())

    policy.save_pretrained(tmp_path)
    loaded = HealthConditionedVLA.from_pretrained(tmp_path)
    assert torch.equal(loaded(data.clone())[ACTION_CHUNK_KEY], policy.eval()(data.clone())[ACTION_CHUNK_KEY])


def test_qwen2_backbone_refuses_missing_directory(tmp_path):
    with pytest.raises(FileNotFoundError, match="nothing is downloaded"):
        HealthConditionedVLA(qwen_config(tmp_path / "absent"))


# -- rollouts -----------------------------------------------------------------------------------
class MockArmEnv(EnvBase):
    """Emits the policy's observation keys, records executed actions; episode e ends after
    ``episode_lengths[e]`` steps."""

    def __init__(self, batch_size=(), episode_lengths=None):
        super().__init__(batch_size=torch.Size(batch_size))
        shape = self.batch_size
        image = Bounded(0, 255, (*shape, 3, IMAGE_SIZE, IMAGE_SIZE), dtype=torch.uint8)
        self.observation_spec = Composite(
            observation=Composite(
                image=Composite(agentview=image, wrist=image.clone(), shape=shape),
                state=Unbounded((*shape, 8)),
                health=Bounded(0.0, 1.0, (*shape, 7)),
                shape=shape,
            ),
            language_instruction=NonTensor(shape=shape, example_data=INSTRUCTIONS[0]),
            shape=shape,
        )
        self.action_spec = Bounded(-1.0, 1.0, (*shape, 7))
        self.reward_spec = Unbounded((*shape, 1))
        lengths = episode_lengths if episode_lengths is not None else [1000] * shape.numel()
        self.episode_lengths = torch.tensor(lengths).reshape(shape)
        self.steps = torch.zeros(shape, dtype=torch.long)
        self.generator = torch.Generator().manual_seed(0)
        self.executed = []

    def _observation(self) -> TensorDict:
        shape = self.batch_size
        images = torch.randint(0, 256, (2, *shape, 3, IMAGE_SIZE, IMAGE_SIZE), dtype=torch.uint8,
                               generator=self.generator)
        health = torch.ones(*shape, 7)
        health[..., 1] = 0.5
        zeros = torch.zeros(*shape, 1, dtype=torch.bool)
        return TensorDict(
            {
                "observation": {
                    "image": {"agentview": images[0], "wrist": images[1]},
                    "state": torch.randn(*shape, 8, generator=self.generator),
                    "health": health,
                },
                "language_instruction": NonTensorData(INSTRUCTIONS[0], batch_size=shape),
                "done": zeros,
                "terminated": zeros.clone(),
            },
            batch_size=shape,
        )

    def _reset(self, tensordict):
        reset = None if tensordict is None else tensordict.get("_reset", None)
        if reset is None:
            self.steps.zero_()
        else:
            self.steps[reset.reshape(self.batch_size)] = 0
        return self._observation()

    def _step(self, tensordict):
        self.executed.append(tensordict["action"].clone())
        self.steps += 1
        out = self._observation()
        done = (self.steps >= self.episode_lengths).unsqueeze(-1)
        out.set("done", done)
        out.set("terminated", done.clone())
        out.set("reward", torch.zeros(*self.batch_size, 1))
        return out

    def _set_seed(self, seed):
        return seed


def count_calls(policy) -> list:
    calls = []
    policy.register_forward_pre_hook(lambda module, args: calls.append(args[0].batch_size))
    return calls


def test_rollout_with_multistep_actor_wrapper_executes_chunks():
    policy = tiny_policy()
    calls = count_calls(policy)
    env = TransformedEnv(MockArmEnv([3], episode_lengths=[6, 100, 100]), InitTracker())
    rollout = env.rollout(20, MultiStepActorWrapper(policy, n_steps=CHUNK_SIZE), break_when_any_done=False)

    assert rollout.batch_size == (3, 20)
    # Queries at t = 0 (all), 6 (env 0 reset), 8 (envs 1, 2), 12 (env 0 reset), 16 (envs 1, 2), 18 (env 0).
    assert [tuple(size) for size in calls] == [(3,), (1,), (2,), (1,), (2,), (1,)]
    chunks, counter = rollout[ACTION_CHUNK_KEY], rollout["counter"].squeeze(-1)
    executed = chunks.gather(2, (counter - 1)[..., None, None].expand(3, 20, 1, 7)).squeeze(2)
    assert torch.equal(rollout["action"], executed)
    assert torch.equal(torch.stack(env.base_env.executed, dim=1), rollout["action"])
    assert counter[0].tolist()[:8] == [1, 2, 3, 4, 5, 6, 1, 2]
    assert counter[1].tolist()[:10] == [1, 2, 3, 4, 5, 6, 7, 8, 1, 2]


@pytest.mark.parametrize("batch_size", [(), (3,)])
def test_rollout_with_multiaction_executes_whole_chunks(batch_size):
    policy = tiny_policy()
    calls = count_calls(policy)
    env = TransformedEnv(MockArmEnv(batch_size), MultiAction.from_vla(stack_rewards=False))
    rollout = env.rollout(3, policy)

    assert len(calls) == 3 and len(env.base_env.executed) == 3 * CHUNK_SIZE
    executed = torch.stack(env.base_env.executed, dim=-2).unflatten(-2, (3, CHUNK_SIZE))
    assert torch.equal(executed, rollout[ACTION_CHUNK_KEY])


class _CountingChunkPolicy(torch.nn.Module):
    """Chunk k of call n is filled with 100 n + k: the executed actions show when it was queried."""

    def __init__(self) -> None:
        super().__init__()
        self.calls = 0

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        steps = torch.arange(8, dtype=torch.float32).reshape(8, 1).expand(8, 7)
        return (100 * self.calls + steps).expand(*state.shape[:-1], 8, 7).clone()


def test_chunked_policy_runs_chunks_open_loop_and_replans_at_reset():
    from hvla.envs import DegradedArmEnv
    from hvla.modules import ChunkedPolicy

    counting = _CountingChunkPolicy()
    policy = ChunkedPolicy(TensorDictModule(counting, in_keys=[("observation", "state")], out_keys=[ACTION_CHUNK_KEY]))
    env = TransformedEnv(DegradedArmEnv(task_id=2, cameras=(), seed=0, max_episode_steps=10), InitTracker())
    # Record the actions the policy emits (the env clips them, so read them from the policy's output).
    emitted = []
    td = env.reset()
    for _ in range(20):
        td = policy(td)
        emitted.append(td["action"][0].item())
        td = env.step_and_maybe_reset(td)[1]
    env.close()
    # Episode 1: steps 0-7 from call 1, steps 8-9 from call 2; the reset at step 10 re-queries.
    assert emitted[:10] == [100, 101, 102, 103, 104, 105, 106, 107, 200, 201]
    assert emitted[10:20] == [300, 301, 302, 303, 304, 305, 306, 307, 400, 401]


def test_chunked_policy_can_replan_before_the_chunk_ends():
    from hvla.envs import DegradedArmEnv
    from hvla.modules import ChunkedPolicy

    module = TensorDictModule(_CountingChunkPolicy(), in_keys=[("observation", "state")], out_keys=[ACTION_CHUNK_KEY])
    env = TransformedEnv(DegradedArmEnv(task_id=2, cameras=(), seed=0, max_episode_steps=10), InitTracker())
    policy = ChunkedPolicy(module, execute_steps=3)
    td, emitted = env.reset(), []
    for _ in range(7):
        td = policy(td)
        emitted.append(td["action"][0].item())
        td = env.step_and_maybe_reset(td)[1]
    assert emitted == [100, 101, 102, 200, 201, 202, 300]
    with pytest.raises(ValueError, match="exceeds"):
        ChunkedPolicy(module, execute_steps=9)(env.reset())
    env.close()
    with pytest.raises(ValueError, match="execute_steps"):
        ChunkedPolicy(module, execute_steps=0)
