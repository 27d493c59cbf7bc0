"""The top-down renderer and the rollout GIF."""

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

from mfjax.sim import render


def test_render_state_and_gif(env, jit_reset_to, run_env, tmp_path):
  state = jit_reset_to(jax.random.PRNGKey(0), jnp.int32(0), jnp.int32(0))
  _, (_, worlds, waypoints) = run_env(state, jnp.zeros(3, jnp.float32), jnp.asarray(True))
  frames = render.unstack(worlds, stride=40)  # 3 states
  fig = render.render_state(env.towns, frames[-1], env.config, waypoints=np.asarray(waypoints[80]))
  pixels = render.figure_to_array(fig)
  plt.close(fig)
  assert pixels.ndim == 3 and pixels.shape[2] == 3 and pixels.std() > 10

  # A view updated in place from another state draws exactly what a fresh view of the new state draws.
  fig, ax = plt.subplots(figsize=(6, 6))
  view = render.TopDownView(ax, env.towns, env.config)
  view.update(frames[0], np.asarray(waypoints[0]) + 3.0)
  first = render.figure_to_array(fig)
  view.update(frames[-1], np.asarray(waypoints[80]))
  np.testing.assert_array_equal(render.figure_to_array(fig), pixels)
  assert np.any(first != pixels)  # the two states do look different
  plt.close(fig)

  path = tmp_path / "rollout.gif"
  render.save_gif(str(path), env.towns, frames, env.config, view_m=30.0)
  assert path.stat().st_size > 1000


def test_frame_grabber_draws_exactly_what_a_full_redraw_draws(env, jit_reset_to, run_env):
  """Blitted frames of a top-down view beside a changing image panel equal full redraws of a twin figure, pixel for pixel.

  The last frames move an equal-aspect axes' box (new limits of another shape), which must redraw the background.
  """
  state = jit_reset_to(jax.random.PRNGKey(0), jnp.int32(0), jnp.int32(0))
  _, (_, worlds, waypoints) = run_env(state, jnp.zeros(3, jnp.float32), jnp.asarray(True))
  frames = render.unstack(worlds, stride=20)
  rng = np.random.default_rng(0)
  panels = rng.integers(0, 255, (len(frames) + 2, 12, 20, 3), dtype=np.uint8)

  def figure():
    fig = plt.figure(figsize=(6, 3), dpi=60)
    top, side, box = fig.add_subplot(1, 3, 1), fig.add_subplot(1, 3, 2), fig.add_subplot(1, 3, 3)
    image = side.imshow(panels[0], interpolation="nearest", aspect="auto")
    side.set_title("panel")  # static, outside the axes
    side.set_xticks([])
    side.set_yticks([])
    (line,) = box.plot([0, 1], [0, 1], lw=3)
    box.set_aspect("equal")
    box.set_facecolor("#c8c800")  # a background unlike the figure's, so a stale one would show
    box.set_xticks([])
    box.set_yticks([])
    return fig, render.TopDownView(top, env.towns, env.config, view_m=30.0), image, line

  def draw(view, image, line, t):
    view.update(frames[min(t, len(frames) - 1)], np.asarray(waypoints[20 * min(t, len(frames) - 1)]))
    image.set_data(panels[t])
    line.axes.set_xlim(0, 1 + (t >= len(frames)))  # the last two frames: a wider box

  blit_fig, blit_view, blit_image, blit_line = figure()
  grabber = render.FrameGrabber(blit_fig, blit_view.dynamic + [blit_image, blit_line])
  full_fig, full_view, full_image, full_line = figure()
  grabbed, reference = [], []
  for t in range(len(frames) + 2):
    draw(blit_view, blit_image, blit_line, t)
    grabbed.append(grabber.grab())
    draw(full_view, full_image, full_line, t)
    reference.append(render.figure_to_array(full_fig))
  plt.close(blit_fig)
  plt.close(full_fig)
  for t, (a, b) in enumerate(zip(grabbed, reference)):
    np.testing.assert_array_equal(a, b, err_msg=f"frame {t}")
  assert all(np.any(a != b) for a, b in zip(reference[1:], reference[:-1]))  # every frame changed something
