"""The viewer renders real env states to non-blank PNG and GIF files."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

from otd3_jax import env as E
from otd3_jax.env import viewer


@pytest.fixture(scope="module")
def rollout():
    """An env (few beams: fast to compile) and 3 single-copy states of one rollout."""
    env = E.make("train-crowded", num_beams=40)
    step = jax.jit(env.step)
    states = [jax.jit(env.reset)(jax.random.PRNGKey(0))]
    for a in ([1.0, 0.0, 0.0], [0.5, 0.5, 0.5]):
        states.append(step(states[-1], jnp.asarray(a)))
    return env, states


@pytest.mark.slow  # Default-suite budget (issue 17): renders a pretrained rollout; -m slow runs it.
def test_png(rollout, tmp_path):
    env, states = rollout
    path = tmp_path / "frame.png"
    trail = np.stack([np.asarray(s.pipeline_state.pose[:2]) for s in states])
    viewer.save_png(states[-1], env.params, str(path), trail=trail)
    img = np.asarray(Image.open(path).convert("RGB"))
    assert img.shape == (viewer.FIGSIZE[1] * viewer.DPI, viewer.FIGSIZE[0] * viewer.DPI, 3)
    assert img.std() > 0  # Not blank.
    # An EnvState renders like the brax State it came from.
    viewer.save_png(states[-1].pipeline_state, env.params, str(tmp_path / "es.png"), trail=trail)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "es.png").convert("RGB")), img)


@pytest.mark.slow  # Default-suite budget (issue 17): renders a pretrained rollout; -m slow runs it.
def test_gif_list_and_stacked(rollout, tmp_path):
    env, states = rollout
    stacked = jax.tree.map(lambda *x: jnp.stack(x), *states)
    for name, s in (("list.gif", states), ("stacked.gif", stacked)):
        path = tmp_path / name
        viewer.save_gif(s, env.params, str(path), fps=4)
        assert path.stat().st_size > 0
        with Image.open(path) as im:
            assert im.n_frames == 3
            assert np.asarray(im.convert("RGB")).std() > 0


@pytest.mark.slow  # Default-suite budget (issue 17): renders a pretrained rollout; -m slow runs it.
def test_rejects_batched_state(rollout, tmp_path):
    env, states = rollout
    batched = jax.tree.map(lambda x: jnp.stack([x, x]), states[0])
    with pytest.raises(ValueError, match="single-copy"):
        viewer.save_png(batched, env.params, str(tmp_path / "x.png"))
