"""The shipped generalist policy (common/policies): the file is the one its model card
describes (hash, size, observation layout, action bounds, network), it plays the card's
seeded samples again as the card says, `--policy generalist` resolves to it, and a file that
is not the card's is refused naming both."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import pytest

from sguide.common import policies
from sguide.common.evaluate import policy_act, run_episodes
from sguide.common.policies import ShippedPolicyError, file_sha256, read_card, shipped_policy
from sguide.common.policy_file import load_policy_file
from sguide.common.sim import TurtlebotEnv, layout_for, resolve_world, sample_goal_set
from sguide.common.sim.world import load_world, world_files, world_folder

NAME = "generalist"
CODES = {"reach": "r", "crash": "c", "timeout": "t"}


@pytest.fixture(scope="module")
def card() -> dict:
    return read_card(NAME)


def test_the_file_is_the_one_its_card_describes(card):
    path = shipped_policy(NAME)
    assert card["sha256"] == file_sha256(path)
    assert card["size_bytes"] == path.stat().st_size < 2_000_000
    _, cfg = load_policy_file(path)
    lay = layout_for(cfg.sim, resolve_world(cfg.sim.world))
    obs = card["observation"]
    assert (obs["kind"], obs["beams"], obs["stack"], obs["dim"]) == (
        lay.kind, lay.beams, lay.stack, lay.dim,
    )  # fmt: skip
    assert (obs["fov_deg"], obs["max_range"], obs["laser_scale"]) == (
        lay.fov_deg, lay.max_range, lay.laser_scale,
    )  # fmt: skip
    assert obs["laser_rays"] == cfg.sim.laser_rays and obs["trail"] == lay.trail
    assert card["actions"]["v"] == [cfg.sim.v_min, cfg.sim.v_max]
    assert card["actions"]["w"] == [-cfg.sim.w_max, cfg.sim.w_max]
    assert card["network"]["hidden"] == cfg.ddpg.hidden
    # The table covers every named laser world, the held-out set and the field set.
    sets = {e["set"] for e in card["evaluation"]}
    assert sets >= {"stage", "corridor", "office", "cluttered", "warehouse", "heldout", "field"}


@pytest.mark.slow
def test_it_plays_the_cards_seeded_samples_again(card):
    """Each sample's episodes, run again here: at most one episode per sample may end
    otherwise (the arithmetic of another CPU can move a close call)."""
    path = shipped_policy(NAME)
    for sample in card["sample"]:
        folder = world_folder(sample["world"])
        worlds = [load_world(f) for f in world_files(folder)] if folder else [sample["world"]]
        played = []
        for w in worlds[: sample["worlds"]]:
            w = resolve_world(w)
            policy, cfg = load_policy_file(path, [f"sim.world={w.source}"])
            env = TurtlebotEnv(world=w, config=cfg.sim)
            try:
                goals = sample_goal_set(w, sample["goals"], sample["seed"])
                result = run_episodes(env, policy_act(policy), goals)
            finally:
                env.close()
            played.append("".join(CODES[e] for e in result.events))
        got, want = " ".join(played), sample["events"]
        assert len(got) == len(want)
        differ = sum(a != b for a, b in zip(got, want, strict=True))
        assert differ <= 1, f"{sample['set']}: played {got!r}, the card says {want!r}"
        # The sample agrees with the card's table of the same set (its success rate).
        table = next(e for e in card["evaluation"] if e["set"] == sample["set"])
        assert got.count("r") / (len(got) - got.count(" ")) >= table["success_rate"] - 0.2


def test_the_name_resolves_wherever_a_policy_file_goes(tmp_path):
    done = subprocess.run(
        [sys.executable, "-m", "sguide.cli", "eval", "--policy", NAME, "--world", "stage"]
        + ["--episodes", "3", "--seed", "777"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=tmp_path,  # not a path: the shipped policy's name
    )
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout.strip().splitlines()[-1])["episodes"] == 3


def test_a_file_that_is_not_its_cards_is_refused_naming_both(tmp_path, monkeypatch):
    for suffix in (".safetensors", ".md"):
        shutil.copy2(policies.POLICIES_DIR / f"{NAME}{suffix}", tmp_path / f"{NAME}{suffix}")
    monkeypatch.setattr(policies, "POLICIES_DIR", tmp_path)
    assert shipped_policy(NAME) == tmp_path / f"{NAME}.safetensors"  # the copy is fine
    data = bytearray((tmp_path / f"{NAME}.safetensors").read_bytes())
    data[-1] ^= 0xFF  # one weight's last byte
    (tmp_path / f"{NAME}.safetensors").write_bytes(bytes(data))
    with pytest.raises(ShippedPolicyError) as e:
        shipped_policy(NAME)
    message = str(e.value)
    assert f"{NAME}.safetensors" in message and f"{NAME}.md" in message
    assert file_sha256(tmp_path / f"{NAME}.safetensors") in message
    with pytest.raises(ValueError, match="model card"):
        load_policy_file(NAME)  # through every loader: read_policy_file resolves the name
