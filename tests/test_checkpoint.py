"""Checkpoints: exact round trip (empty leaves too), latest *complete* step, config checks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from lf2wb_jax import checkpoint as ckpt


def _tree():
    return {
        "params": {"w": jnp.arange(6.0).reshape(2, 3), "b": jnp.array([0.5], jnp.float32)},
        "keys": jax.random.split(jax.random.PRNGKey(1), 4),
        "done": jnp.array([True, False]),
        "empty": jnp.zeros((4, 0)),  # like mjx.Data.act of a model without actuators
        "none": None,
        "step": jnp.asarray(7, jnp.int32),
    }


CONFIG = {"ppo": {"gamma": 0.99, "sizes": (1, 2)}, "run": {"iterations": 4, "run_dir": "a"}}


def _save(directory, steps, config=CONFIG, tree=None):
    manager = ckpt.open_manager(directory, max_to_keep=None)
    for step in steps:
        t = tree or _tree()
        ckpt.save(manager, step, t, config, policy={"params": t["params"]})
    manager.wait_until_finished()
    manager.close()


def test_round_trip_is_exact_including_empty_and_none_leaves(tmp_path):
    _save(tmp_path, [3])
    tree = _tree()
    restored, step = ckpt.restore(tmp_path, jax.eval_shape(lambda: tree), CONFIG)
    assert step == 3
    assert jax.tree.structure(restored) == jax.tree.structure(tree)
    for a, b in zip(jax.tree.leaves(restored), jax.tree.leaves(tree), strict=True):
        assert a.dtype == b.dtype and a.shape == b.shape
        np.testing.assert_array_equal(a, b)
    policy = ckpt.restore_policy(tmp_path)
    np.testing.assert_array_equal(policy["params"]["w"], tree["params"]["w"])


def test_a_state_of_an_older_layout_is_named_so_and_damage_is_not(tmp_path):
    """A checkpoint whose state lacks a leaf the present state has (a field added since, e.g.
    the env's thigh-contact counter of session 29) fails to restore as an OlderLayoutError that
    names the leaf; a truncated checkpoint of the present layout stays plain damage."""
    _save(tmp_path / "old", [3])
    newer = dict(_tree(), info={"thigh_contact_steps": jnp.zeros(2, jnp.int32)})
    with pytest.raises(ckpt.OlderLayoutError, match="older layout") as err:
        ckpt.restore(tmp_path / "old", jax.eval_shape(lambda: newer))
    assert err.value.missing == ["info.thigh_contact_steps"]
    assert err.value.path == tmp_path / "old" / "3"
    _save(tmp_path / "cut", [3])
    for f in (tmp_path / "cut" / "3" / "state").rglob("d/*"):
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 3])
    with pytest.raises(ckpt.DamagedCheckpointError) as err:
        ckpt.restore(tmp_path / "cut", jax.eval_shape(_tree))
    assert not isinstance(err.value, ckpt.OlderLayoutError), err.value


def test_latest_step_ignores_an_unfinished_save(tmp_path):
    _save(tmp_path, [2, 4])
    # What a kill in the middle of saving step 6 leaves behind: Orbax's temporary directory.
    (tmp_path / "6.orbax-checkpoint-tmp-1234").mkdir()
    (tmp_path / "6.orbax-checkpoint-tmp-1234" / "state").mkdir()
    assert ckpt.latest_step(tmp_path) == 4
    _, step = ckpt.restore(tmp_path, jax.eval_shape(_tree))
    assert step == 4
    assert ckpt.latest_step(tmp_path / "missing") is None


def test_config_mismatch_names_the_fields_and_allows_run_length_changes(tmp_path):
    _save(tmp_path, [1])
    longer = {"ppo": {"gamma": 0.99, "sizes": [1, 2]}, "run": {"iterations": 8, "run_dir": "b"}}
    assert ckpt.check_config(tmp_path, longer) == 1  # tuples == lists; resumable fields ignored
    other = {"ppo": {"gamma": 0.98, "sizes": (1, 2)}, "run": {"iterations": 4, "run_dir": "a"}}
    with pytest.raises(
        ckpt.ConfigMismatchError, match=r"ppo\.gamma: checkpoint=0\.99 current=0\.98"
    ):
        ckpt.restore(tmp_path, jax.eval_shape(_tree), other)
    # A field the checkpoint predates (the code gained it later) is no mismatch: it is named by
    # added_fields, and the resume takes its current value. One the checkpoint has is checked.
    extra = {**CONFIG, "policy": {"init_std": 1.0}}
    assert ckpt.check_config(tmp_path, extra) == 1
    saved, _ = ckpt.read_config(tmp_path)
    assert ckpt.added_fields(saved, extra) == {"policy.init_std": 1.0}
    assert ckpt.added_fields(saved, {**extra, "run": {**CONFIG["run"], "time_budget_min": 8}}) == {
        "policy.init_std": 1.0
    }  # resumable run fields are never "added"
    assert ckpt.config_differences(saved, extra) == [
        "policy.init_std: checkpoint='<missing>' current=1.0"
    ]
    with pytest.raises(ckpt.ConfigMismatchError, match="ppo.gamma"):
        ckpt.check_config(tmp_path, {**extra, "ppo": {**CONFIG["ppo"], "gamma": 0.5}})


def test_restore_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        ckpt.restore(tmp_path, jax.eval_shape(_tree))
