"""examples/train_sb3.py (the learning baselines): a short SAC and PPO run on the model engine, the
saved policies evaluated through ``needlesim evaluate``'s outside-policy path, reproducibility for a
seed, and the output folder's rules. Skipped without the ``rl`` extra (stable-baselines3)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

pytest.importorskip("stable_baselines3", reason='stable-baselines3 is not installed (pip install "needlesim[rl]")')

import torch  # noqa: E402  (a dependency of stable-baselines3)

from needlesim.evaluate import evaluate  # noqa: E402

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


@pytest.fixture
def train_sb3(monkeypatch):
    monkeypatch.syspath_prepend(str(EXAMPLES))
    import train_sb3

    return train_sb3


def run(train_sb3, out, *extra):
    return train_sb3.main(["--out", str(out), "--engines", "model", "--episodes", "1", "--workers", "1", *extra])


def parameters(path):
    from stable_baselines3 import SAC

    return SAC.load(path, device="cpu").policy.state_dict()


def test_trains_saves_and_evaluates_both_algorithms_and_is_reproducible(train_sb3, tmp_path, monkeypatch):
    out = tmp_path / "sb3"
    assert run(train_sb3, out, "--sac-steps", "200", "--ppo-steps", "64") == 0
    result = json.loads((out / train_sb3.RESULT_NAME).read_text())
    for algorithm, steps in (("sac", 200), ("ppo", 2048)):  # PPO: one whole rollout
        assert (out / f"{algorithm}.zip").is_file()
        assert result[algorithm]["steps"] == steps and result[algorithm]["train_wall_s"] > 0
        assert result[algorithm]["model"]["mean"]["abs_tip_final_mm"] >= 0
        assert "sim" not in result[algorithm]

    monkeypatch.setenv(train_sb3.MODEL_DIR_VARIABLE, str(out))  # the path `needlesim evaluate` takes
    evaluation = evaluate("train_sb3:make_sac_policy", episodes=1, env_engine="model", workers=1, verbose=False)
    assert evaluation.mean == result["sac"]["model"]["mean"]

    first = parameters(out / "sac.zip")
    assert run(train_sb3, out, "--sac-steps", "200", "--ppo-steps", "0") == 0  # its own folder: replaced
    assert sorted(path.name for path in out.iterdir()) == [".needlesim-result", "sac.zip", "train_sb3.json"]
    again = parameters(out / "sac.zip")
    assert all(torch.equal(first[name], again[name]) for name in first)


def test_refuses_a_folder_it_did_not_write_and_a_missing_model(train_sb3, tmp_path, capsys, monkeypatch):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    assert run(train_sb3, foreign, "--sac-steps", "10", "--ppo-steps", "0") == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "not an output folder of train_sb3.py" in error
    assert [path.name for path in foreign.iterdir()] == ["notes.txt"]

    monkeypatch.setenv(train_sb3.MODEL_DIR_VARIABLE, str(foreign))
    with pytest.raises(ValueError, match="no saved PPO model"):
        evaluate("train_sb3:make_ppo_policy", episodes=1, env_engine="model", workers=1, verbose=False)
