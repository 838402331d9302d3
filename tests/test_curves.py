"""Learning-curve plots: stages of warm-started runs summed, overlays, the command line."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lf2wb_jax import curves


def _rows(n: int, stage: int | None = None, steps: int = 100) -> list[dict]:
    rows = [
        {"env_steps": steps * (i + 1), "time/iteration_s": 6.0, "rollout/reward_per_step": 0.1 * i,
         "episode/length": 50.0 + i, "episode/count": float(i % 2)}
        for i in range(n)
    ]  # fmt: skip
    return rows if stage is None else [{**r, curves.STAGE_KEY: stage} for r in rows]


def test_stages_continue_the_env_steps_and_minutes():
    rows = _rows(2, 0) + _rows(3, 1, steps=10)
    np.testing.assert_array_equal(curves.cumulative_env_steps(rows), [100, 200, 210, 220, 230])
    np.testing.assert_allclose(curves.training_minutes(rows), 0.1 * np.arange(1, 6))
    assert curves.stage_starts(rows) == [2]
    assert curves.stage_starts(_rows(3)) == []  # a run without history is one stage


def test_overlay_and_command_line(tmp_path, capsys):
    for name, n in (("a", 3), ("b", 4)):
        (tmp_path / name).mkdir()
        text = "".join(json.dumps(r) + "\n" for r in _rows(n))
        (tmp_path / name / "metrics.jsonl").write_text(text)
    out = curves.plot_curves({"a": _rows(3), "b": _rows(4)}, tmp_path / "o.png")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    curves.main([str(tmp_path / "a"), "--terms", str(tmp_path / "t.png")])
    assert (tmp_path / "a" / "curves.png").is_file() and (tmp_path / "t.png").is_file()
    curves.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "ab.png")])
    assert (tmp_path / "ab.png").is_file()
    with pytest.raises(SystemExit):  # an overlay needs its own --out
        curves.main([str(tmp_path / "a"), str(tmp_path / "b")])
    with pytest.raises(SystemExit) as err:
        curves.main([str(tmp_path / "missing")])
    assert err.value.code == 2 and "no metrics.jsonl" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no metrics rows"):
        curves.plot_curves([], tmp_path / "e.png")
