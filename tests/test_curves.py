"""Learning-curve plots: stages of warm-started runs summed, overlays, the command line."""

from __future__ import annotations

import json
from pathlib import Path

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
    clipped = [{**r, "env/reward/x": -0.01, "env/reward_clipped": 0.4} for r in _rows(3)]
    assert curves.plot_reward_terms(clipped, tmp_path / "c.png").read_bytes()[:4] == b"\x89PNG"
    curves.main([str(tmp_path / "a"), str(tmp_path / "b"), "--out", str(tmp_path / "ab.png")])
    assert (tmp_path / "ab.png").is_file()
    with pytest.raises(SystemExit):  # an overlay needs its own --out
        curves.main([str(tmp_path / "a"), str(tmp_path / "b")])
    assert "pass --out" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        curves.main([str(tmp_path / "missing")])
    assert err.value.code == 2 and "no metrics.jsonl" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no metrics rows"):
        curves.plot_curves([], tmp_path / "e.png")


def test_schedule_comparison_means_the_rows_before_each_point(tmp_path):
    from benchmarks.compare_schedules import table, window_mean

    rows = _rows(10)  # 0.1 training minutes per row, reward 0.1 * i
    x = curves.training_minutes(rows)
    # Rows with minutes in (0.5 - 0.3, 0.5]: rows 2, 3, 4 (minutes 0.3, 0.4, 0.5).
    assert window_mean(rows, x, 0.5, 0.3, "rollout/reward_per_step") == pytest.approx(0.3)
    # Episode lengths only from rows where an episode ended (odd i): rows 3 and 5 of (0.3, 0.6].
    assert window_mean(rows, x, 0.6, 0.35, "episode/length") == pytest.approx(54.0)
    assert np.isnan(window_mean(rows, x, 0.5, 0.3, "loss/map_mse"))
    for name, (envs, mb, n) in {"a": (4096, 64, 10), "b": (1024, 16, 4)}.items():
        run = tmp_path / name
        run.mkdir()
        ppo = {"num_envs": envs, "window_length": 320, "num_epochs": 4, "num_minibatches": mb}
        env = {"control": {"collision": "feet" if name == "a" else "feet_shanks"}, "seed": 1}
        run_cfg = {"run_dir": name, "seed": int(name == "b"), "time_budget_min": envs / 1e3}
        config = {"ppo": ppo, "env": env, "run": run_cfg}
        (run / "config.json").write_text(json.dumps({"config": config}))
        text = "".join(json.dumps({**r, "time/env_steps_per_s": 1.0}) + "\n" for r in _rows(n))
        (run / "metrics.jsonl").write_text(text)
    # The device comes from the line train.py logs; a run without one says so.
    (tmp_path / "a" / "train.log").write_text("run directory: a\ndevices: 1 x Fake GPU (gpu)\n")
    out = table([tmp_path / "a", tmp_path / "b"], smooth_min=0.2)
    assert "| 1 x Fake GPU (gpu) |" in out.splitlines()[2] and "| not in the log |" in out
    # Other differing fields name themselves (the seed too); bookkeeping such as the run dir or
    # the time budget, and the schedule's own columns, do not.
    assert out.splitlines()[2].endswith("| env.control.collision=feet, run.seed=0 |")
    assert out.splitlines()[3].endswith("| env.control.collision=feet_shanks, run.seed=1 |")
    assert "| `a` | 4096 x 320 | 4 x 64 | 195 | 10 |" in out
    assert "| `b` | 1024 x 320 | 4 x 16 | 195 | 4 |" in out
    assert "at 0.40 training min" in out  # the shorter run's minutes
    # b at its end: mean reward of rows with minutes in (0.2, 0.4] = rows 2, 3 -> 0.25.
    assert "| `b` | at its end (0.40 min) | +0.2500 |" in out
    # At b's 400 env steps, over the steps each run collects in 0.2 min (200): rows 2, 3 of a.
    assert "| `a` | at 0.0 M env steps | +0.2500 |" in out
    assert "| `a` | at 0.40 training min | +0.2500 |" in out


def test_learner_panels_and_no_history(tmp_path, monkeypatch):
    """`--learner` plots the learner's health of every run; `--no-history` leaves out the rows
    of the runs a run was warm-started from (history.jsonl), which are plotted by default."""
    run = tmp_path / "r"
    run.mkdir()
    learner = {"ppo/learning_rate": 1e-4, "ppo/kl_actor": 0.02, "ppo/action_mean_absmax": 40.0}
    (run / "metrics.jsonl").write_text(
        "".join(json.dumps({**r, **learner}) + "\n" for r in _rows(3))
    )
    (run / "history.jsonl").write_text("".join(json.dumps(r) + "\n" for r in _rows(2, 0)))
    seen = {}

    def spy(rows, out, title=""):  # noqa: ANN001, ANN202
        seen[Path(out).name] = list(rows)
        return Path(out)

    monkeypatch.setattr(curves, "plot_curves", spy)
    monkeypatch.setattr(curves, "plot_learner", spy)
    curves.main([str(run), "--out", str(tmp_path / "c.png"), "--learner", str(tmp_path / "l.png")])
    assert len(seen["c.png"]) == len(seen["l.png"]) == 5  # 2 of the source's + 3 of its own
    curves.main([str(run), "--no-history", "--out", str(tmp_path / "c.png")])
    assert [r["env_steps"] for r in seen["c.png"]] == [100, 200, 300]
    monkeypatch.undo()
    # A row before a metric existed is a gap (NaN), not a crash or a zero on the log scale.
    rows = _rows(2, 0) + [{**r, **learner, curves.STAGE_KEY: 1} for r in _rows(3)]
    np.testing.assert_array_equal(
        curves.signal(rows, "ppo/learning_rate"), [np.nan, np.nan, 1e-4, 1e-4, 1e-4]
    )
    out = curves.plot_learner({"a": rows, "b": _rows(3)}, tmp_path / "l.png", title="t")
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="no metrics rows"):
        curves.plot_learner([], tmp_path / "e.png")


def test_level_panel_adds_each_terrain_type_for_one_run(tmp_path, monkeypatch):
    """One run's level panel draws every `curriculum/level/<type>` beside the mean (gaps where
    older rows lack them); an overlay of several runs draws the means only."""
    typed = [
        {**r, "curriculum/level_mean": 1.5, "curriculum/level/flat": 5.0, "curriculum/level/gaps": 0.5}
        for r in _rows(3)
    ]  # fmt: skip
    rows = [{**r, "curriculum/level_mean": 1.0} for r in _rows(2)] + typed
    assert curves.level_type_keys(rows) == ["curriculum/level/flat", "curriculum/level/gaps"]
    saved = {}
    save = curves._save

    def keep(fig, out):  # noqa: ANN001, ANN202
        saved[Path(out).name] = [line.get_ydata() for line in fig.axes[2].get_lines()]
        return save(fig, out)

    monkeypatch.setattr(curves, "_save", keep)
    assert curves.plot_curves(rows, tmp_path / "one.png").read_bytes()[:4] == b"\x89PNG"
    mean, flat, gaps = saved["one.png"]
    np.testing.assert_array_equal(mean, [1.0, 1.0, 1.5, 1.5, 1.5])
    np.testing.assert_array_equal(flat, [np.nan, np.nan, 5.0, 5.0, 5.0])
    np.testing.assert_array_equal(gaps, [np.nan, np.nan, 0.5, 0.5, 0.5])
    curves.plot_curves({"a": rows, "b": typed}, tmp_path / "two.png")
    assert len(saved["two.png"]) == 2  # the two runs' means


def test_the_arms_table_names_what_changes_learning_not_bookkeeping():
    """compare_schedules.differing_fields: a warm start's curriculum lanes and optimiser are
    what an arm compares (listed); its time budget and progress bar are not (left out)."""
    from benchmarks.compare_schedules import differing_fields
    from lf2wb_jax import config as C

    base = C.to_dict(C.tiny_config())
    lanes = C.to_dict(
        C.apply_overrides(
            C.tiny_config(),
            {"run.init_from": "src", "run.init_curriculum": True, "run.time_budget_min": 5.0},
        )
    )
    cells = differing_fields({Path("a"): base, Path("b"): lanes})
    assert cells[Path("b")] == "run.init_curriculum=True, run.init_from=src"
    assert cells[Path("a")] == "run.init_curriculum=False, run.init_from=None"


def test_the_arms_table_fills_a_field_an_older_run_predates(tmp_path):
    """compare_schedules.read_config: a run written before a flag existed reads as the flag's
    preset value, so it differs from a later run only where that run set the flag."""
    from benchmarks.compare_schedules import differing_fields, read_config
    from lf2wb_jax import config as C

    new = C.to_dict(
        C.apply_overrides(C.paper_config(), {"env.curriculum.thigh_contact_blocks_promotion": True})
    )
    old = C.to_dict(C.paper_config())
    del old["env"]["curriculum"]["thigh_contact_blocks_promotion"]  # written before the flag
    same = C.to_dict(C.paper_config())
    for name, cfg in {"old": old, "new": new, "same": same}.items():
        (tmp_path / name).mkdir()
        payload = {"preset": "paper", "config": cfg}
        (tmp_path / name / "config.json").write_text(json.dumps(payload))
    configs = {tmp_path / n: read_config(tmp_path / n) for n in ("old", "new", "same")}
    cells = differing_fields(configs)
    key = "env.curriculum.thigh_contact_blocks_promotion"
    assert cells[tmp_path / "old"] == f"{key}=False"
    assert cells[tmp_path / "new"] == f"{key}=True"
    assert cells[tmp_path / "same"] == f"{key}=False"
    # Two runs that agree once the old one is filled show no difference at all.
    del configs[tmp_path / "new"]
    assert set(differing_fields(configs).values()) == {"-"}
