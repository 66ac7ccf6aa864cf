"""Bad input to the policy, the env and the trainer: a clear error or a documented behaviour, never a silently wrong result."""

import shutil
import warnings

import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import torch
from tensordict import TensorDict
from test_modules import observation, tiny_policy
from test_training import CONFIG, _base, dataset_root  # noqa: F401 (a fixture)

from hvla.data import open_training_dataset
from hvla.data.features import META_SUCCESS
from hvla.envs import DegradedArmEnv
from hvla.keys import ACTION_CHUNK_KEY, STATE_KEY, image_key
from hvla.modules import HashingTokenizer
from hvla.trainers import TrainConfig, train


# -- the policy ---------------------------------------------------------------------------------
def test_a_float_image_in_0_255_is_refused():
    data = observation(2)
    data[image_key("agentview")] = data[image_key("agentview")].float()  # 0..255 as float
    with pytest.raises(ValueError, match=r"agentview image: float images must lie in \[0, 1\] \(uint8 for 0..255\)"):
        tiny_policy()(data)
    data[image_key("agentview")] = data[image_key("agentview")] / 255  # the same image in [0, 1]
    assert torch.isfinite(tiny_policy()(data)[ACTION_CHUNK_KEY]).all()


def test_a_nan_state_is_refused():
    data = observation(2)
    data[STATE_KEY][1, 3] = float("nan")
    with pytest.raises(ValueError, match=r"observation.state must be finite, got 1 NaN or inf value"):
        tiny_policy()(data)


def test_the_tokenizer_reads_any_script_and_ascii_as_before():
    tokenizer = HashingTokenizer(vocab_size=4096, max_tokens=8)
    ids = tokenizer(["ramasse le bol à côté", "拿起 碗", "", "pick_up the BOWL!"], torch.device("cpu"))
    assert (ids[0] > 0).sum() == 5 and (ids[1] > 0).sum() == 2 and (ids[2] == 0).all()
    assert not torch.equal(ids[0], tokenizer(["ramasse le bol a cote"], torch.device("cpu"))[0])  # accents count
    assert torch.equal(ids[3, :4], tokenizer(["pick up the bowl"], torch.device("cpu"))[0, :4])  # [a-z0-9]+ as before


def test_words_past_the_limit_are_dropped_with_one_warning():
    tokenizer = HashingTokenizer(vocab_size=64, max_tokens=4)
    text = "pick up the black bowl"
    with pytest.warns(UserWarning, match=r"has 5 words; the backbone reads the first 4 \(max_instruction_tokens\)"):
        first = tokenizer([text], torch.device("cpu"))
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        again = tokenizer([text, text], torch.device("cpu"))
    assert not record  # once per instruction
    assert torch.equal(again[0], first[0]) and torch.equal(first[0], tokenizer(["pick up the black"], torch.device("cpu"))[0])


# -- the env -------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def env():
    env = DegradedArmEnv(task_id=0, cameras=())
    yield env
    env.close()


def test_health_none_in_the_reset_tensordict_means_the_default(env):
    out = env.reset(TensorDict({"health": None}))
    assert torch.equal(out["observation", "health"], torch.ones(7))


def test_a_health_that_is_not_a_tensor_is_named(env):
    with pytest.raises(ValueError, match="'health' in the TensorDict must be a tensor"):
        env.reset(TensorDict({"health": "healthy"}))


def test_an_action_of_the_wrong_shape_is_named(env):
    state = env.reset()
    state["action"] = torch.zeros(6)
    with pytest.raises(ValueError, match=r"action must have shape \(7,\) .*got \(6,\)"):
        env.step(state)


# -- the trainer -----------------------------------------------------------------------------------
def test_training_on_a_dataset_without_successes_warns(dataset_root, tmp_path):  # noqa: F811
    failed = tmp_path / "failed"
    shutil.copytree(dataset_root, failed)
    for path in (failed / "data").rglob("*.parquet"):
        table = pq.read_table(path)
        column = table.schema.get_field_index(META_SUCCESS)
        falses = pa.array([False] * len(table), type=table.schema.field(column).type)
        pq.write_table(table.set_column(column, META_SUCCESS, falses), path)
    with pytest.warns(UserWarning, match=rf"{failed} holds no successful episode \(2 episodes, all failed\)"):
        train(_base(dataset_root), open_training_dataset(failed), TrainConfig(steps=1, **CONFIG), tmp_path / "run")
