"""benchmarks/untrained_rollout.py's pure parts: the --set parser and the episode summary."""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.untrained_rollout import parse_variant, summarise
from envs import rewards
from envs.lite3 import CAUSE_ORIENTATION, CAUSE_TORSO_CONTACT


def test_parse_variant_reads_json_values_tuples_and_strings():
    assert parse_variant("") == {}
    got = parse_variant("control.action_scale=0.125, episode.thigh_contact_terminates=true,"
                        "terrain.level_deltas=[0, 0.5,1],control.collision=feet")  # fmt: skip
    assert got == {
        "control.action_scale": 0.125,
        "episode.thigh_contact_terminates": True,
        "terrain.level_deltas": (0, 0.5, 1),
        "control.collision": "feet",
    }
    with pytest.raises(ValueError, match="field.path=value"):
        parse_variant("control.kp")


def test_summary_counts_first_episodes_causes_and_clipped_alive_steps():
    steps, n = 5, 3
    o = {k: np.zeros((steps, n)) for k in rewards.TERMS}
    o["done"] = np.zeros((steps, n), bool)
    o["cause"] = np.zeros((steps, n), int)
    o["done"][1, 0], o["cause"][1, 0] = True, CAUSE_TORSO_CONTACT  # env 0 ends at step 2
    o["done"][3, 1], o["cause"][3, 1] = True, CAUSE_ORIENTATION  # env 1 at step 4; env 2 never
    o["alive"] = np.ones((steps, n), bool)
    o["alive"][2:, 0] = False
    o["alive"][4:, 1] = False
    o["raw"] = np.full((steps, n), 0.01)
    o["raw"][0, :] = -0.01  # 3 of the 11 alive steps are negative before the clip
    o["reward"] = np.maximum(o["raw"], 0.0)
    o["dof_acc"][:] = -0.002
    o["vx"] = np.full((steps, n), -0.2)
    o["nose"] = np.zeros((steps, n))
    o["nose"][1, 0] = 0.5  # env 0 ends nose up, env 1 nose down
    o["nose"][3, 1] = -0.5
    s = summarise(o, steps)
    assert s["length"] == pytest.approx((2 + 4 + 5) / 3)
    assert s["ended"] == "2/3"
    assert s["causes"] == "orientation 1, torso_contact 1"
    assert s["clipped"] == pytest.approx(3 / 11)
    assert s["reward"] == pytest.approx(8 * 0.01 / 11)
    assert s["worst"].startswith("dof_acc -0.0020")
    assert s["nose_up"] == "1/2" and s["vx"] == pytest.approx(-0.2)
