"""Rendering of the chain envs, through gym.make / gym.make_vec, reset, step and set_state.

Pixel positions are found from the frame itself: the box interior is the only pure-white region
(``BACKGROUND_COLOUR``), so its bounding box gives the world-to-pixel map independently of the
renderer's own transform. The box spans [-w/2, w/2] on x and [0, h] on y.
"""

from __future__ import annotations

import importlib.util
import os
import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import DependencyNotInstalled

import particle_gym  # noqa: F401  (registers the ids)
from particle_gym.envs.rendering import (
    BACKGROUND_COLOUR,
    PARTICLE_COLOUR,
    SPRING_COLOUR,
    TAIL_COLOUR,
    TARGET_COLOUR,
    WALL_COLOUR,
    Renderer,
)

REACH = "particle_gym/ChainReach-v0"
BOUNCE = "particle_gym/ChainBounce-v0"

needs_pygame = pytest.mark.skipif(importlib.util.find_spec("pygame") is None,
                                  reason="pygame (the render extra) is not installed")


# --- helpers -----------------------------------------------------------------------------------

def box_bounds(box_size):
    """(lower, upper) of the box in x, y: [-w/2, w/2] x [0, h]."""
    w, h = box_size[0], box_size[1]
    return np.array([-w / 2, 0.0]), np.array([w / 2, h])


def interior(frame):
    """(row0, row1, col0, col1): the pixel edges of the white box interior."""
    white = (frame == BACKGROUND_COLOUR).all(axis=-1)
    rows = np.flatnonzero(white.any(axis=1))
    cols = np.flatnonzero(white.any(axis=0))
    return rows[0], rows[-1] + 1, cols[0], cols[-1] + 1


def world_to_pixel(frame, point, box_size):
    """(col, row) ints of world point (x, y[, z]) from the frame's own box interior (y up)."""
    r0, r1, c0, c1 = interior(frame)
    lower, upper = box_bounds(box_size)
    col = c0 + (point[0] - lower[0]) / (upper[0] - lower[0]) * (c1 - c0)
    row = r0 + (upper[1] - point[1]) / (upper[1] - lower[1]) * (r1 - r0)
    return int(round(col)), int(round(row))


def has_colour(frame, col, row, colour, radius=2):
    """Whether ``colour`` is exactly present within ``radius`` px of pixel (col, row)."""
    patch = frame[max(row - radius, 0):row + radius + 1, max(col - radius, 0):col + radius + 1]
    return bool((patch == colour).all(axis=-1).any())


def colour_count(frame, colour):
    return int((frame == colour).all(axis=-1).sum())


def straight_chain(n, y, x0=-0.6, spacing=0.4, dim=2):
    x = np.zeros((n, dim))
    x[:, 0] = x0 + spacing * np.arange(n)
    x[:, 1] = y
    return x


# --- rgb_array ------------------------------------------------------------------------------------

@needs_pygame
def test_rgb_array_frame_headless():
    sdl_before = os.environ.get("SDL_VIDEODRIVER")
    env = gym.make(REACH, render_mode="rgb_array")
    env.reset(seed=0, options={"target": [0.5, 1.5]})
    n = env.unwrapped.params.n_particles
    env.unwrapped.set_state(straight_chain(n, 1.0), np.zeros((n, 2)))  # clear of the walls
    frame = env.render()
    assert isinstance(frame, np.ndarray)
    assert frame.dtype == np.uint8
    assert frame.shape == (480, 480, 3)  # documented: 480 x 480 for the default 2 m x 2 m box
    for colour in (BACKGROUND_COLOUR, WALL_COLOUR, PARTICLE_COLOUR, TAIL_COLOUR, SPRING_COLOUR,
                   TARGET_COLOUR):
        assert colour_count(frame, colour) > 0, colour
    # off-screen only: no window opened, no global SDL setting made
    import pygame

    assert not pygame.display.get_init()
    assert os.environ.get("SDL_VIDEODRIVER") == sdl_before
    # the walls enclose the white interior
    r0, r1, c0, c1 = interior(frame)
    assert (frame[r0 - 1, c0:c1] == WALL_COLOUR).all() and (frame[r1, c0:c1] == WALL_COLOUR).all()
    assert (frame[r0:r1, c0 - 1] == WALL_COLOUR).all() and (frame[r0:r1, c1] == WALL_COLOUR).all()
    env.close()


@needs_pygame
def test_frame_scales_to_box_aspect():
    env = gym.make(REACH, render_mode="rgb_array", box_size=(3.0, 1.5))
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape[1] == 480 and frame.shape[0] < frame.shape[1]
    r0, r1, c0, c1 = interior(frame)
    assert abs((c1 - c0) / (r1 - r0) - 2.0) < 0.02
    env.close()


@needs_pygame
def test_frame_follows_the_chain_with_y_up():
    env = gym.make(REACH, render_mode="rgb_array")
    env.reset(seed=0, options={"target": [-0.8, 1.9]})
    n = env.unwrapped.params.n_particles
    v = np.zeros((n, 2))
    low, high = straight_chain(n, 0.3), straight_chain(n, 1.6)
    env.unwrapped.set_state(low, v)
    frame_low = env.render()
    env.unwrapped.set_state(high, v)
    frame_high = env.render()
    assert not np.array_equal(frame_low, frame_high)
    for frame, here, there in ((frame_low, low, high), (frame_high, high, low)):
        for i in range(n):
            colour = TAIL_COLOUR if i == n - 1 else PARTICLE_COLOUR
            col, row = world_to_pixel(frame, here[i], (2.0, 2.0))
            assert has_colour(frame, col, row, colour), (i, here[i])
            col, row = world_to_pixel(frame, there[i], (2.0, 2.0))
            assert not has_colour(frame, col, row, colour, radius=4), (i, there[i])
    # y up: the chain at 0.3 m is drawn in the lower half of the frame
    rows = np.flatnonzero((frame_low == PARTICLE_COLOUR).all(axis=-1).any(axis=1))
    assert rows.min() > frame_low.shape[0] / 2
    env.close()


@needs_pygame
def test_target_marker_at_projected_target():
    env = gym.make(REACH, render_mode="rgb_array")
    target = np.array([0.5, 1.5])
    env.reset(seed=0, options={"target": target})
    n = env.unwrapped.params.n_particles
    env.unwrapped.set_state(straight_chain(n, 0.3), np.zeros((n, 2)))
    frame = env.render()
    col, row = world_to_pixel(frame, target, (2.0, 2.0))
    assert has_colour(frame, col, row, TARGET_COLOUR, radius=1)
    # not mirrored in y, not mirrored in x
    for wrong in ([0.5, 0.5], [-0.5, 1.5]):
        col, row = world_to_pixel(frame, wrong, (2.0, 2.0))
        assert not has_colour(frame, col, row, TARGET_COLOUR, radius=6), wrong
    # a new target moves the marker
    env.reset(seed=0, options={"target": [-0.5, 1.5]})
    env.unwrapped.set_state(straight_chain(n, 0.3), np.zeros((n, 2)))
    moved = env.render()
    assert has_colour(moved, col, row, TARGET_COLOUR, radius=1)
    env.close()


@needs_pygame
def test_springs_drawn_between_particles():
    env = gym.make(REACH, render_mode="rgb_array")
    env.reset(seed=0, options={"target": [-0.8, 0.2]})
    x = np.array([[-0.6, 1.0], [-0.2, 1.0], [0.2, 1.3], [0.6, 0.7]])
    env.unwrapped.set_state(x, np.zeros_like(x))
    frame = env.render()
    for i in range(len(x) - 1):
        mid = (x[i] + x[i + 1]) / 2
        col, row = world_to_pixel(frame, mid, (2.0, 2.0))
        assert has_colour(frame, col, row, SPRING_COLOUR, radius=1), i
        # 0.1 m off the segment, perpendicular to it, there is no spring
        d = x[i + 1] - x[i]
        normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        col, row = world_to_pixel(frame, mid + 0.1 * normal, (2.0, 2.0))
        assert not has_colour(frame, col, row, SPRING_COLOUR, radius=2), i
    env.close()


@needs_pygame
def test_bounce_frame_shows_target_height():
    rows = []
    for target_height in (1.5, 1.0):
        env = gym.make(BOUNCE, render_mode="rgb_array", target_height=target_height)
        env.reset(seed=0)
        env.step(env.action_space.sample())
        frame = env.render()
        assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
        assert colour_count(frame, PARTICLE_COLOUR) > 0 and colour_count(frame, WALL_COLOUR) > 0
        _, row = world_to_pixel(frame, [0.0, target_height], (2.0, 2.0))
        r0, r1, c0, c1 = interior(frame)
        line = (frame[row - 2:row + 3, c0:c1] == TARGET_COLOUR).all(axis=-1).any(axis=0)
        assert line.mean() > 0.5  # a dashed line across the box
        rows.append(np.flatnonzero((frame == TARGET_COLOUR).all(axis=-1).any(axis=1)))
        env.close()
    assert rows[0].max() < rows[1].min()  # the higher target is drawn higher up


@needs_pygame
def test_dim3_orthographic_projection():
    box = (2.0, 2.0, 1.0)
    env = gym.make(REACH, render_mode="rgb_array", dim=3, box_size=box)
    env.reset(seed=0, options={"target": [0.5, 1.5, 0.2]})
    frame = env.render()
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    col, row = world_to_pixel(frame, [0.5, 1.5], box)
    assert has_colour(frame, col, row, TARGET_COLOUR, radius=1)
    n = env.unwrapped.params.n_particles
    v = np.zeros((n, 3))
    flat = straight_chain(n, 1.0, dim=3)
    deep = flat.copy()
    deep[:, 2] = np.linspace(-0.4, 0.4, n)
    env.unwrapped.set_state(flat, v)
    frame_flat = env.render()
    env.unwrapped.set_state(deep, v)
    frame_deep = env.render()
    assert np.array_equal(frame_flat, frame_deep)  # z is dropped
    for i in range(n):
        col, row = world_to_pixel(frame_deep, deep[i], box)
        assert has_colour(frame_deep, col, row, TAIL_COLOUR if i == n - 1 else PARTICLE_COLOUR)
    # painter's order: where particle 0 and the tail overlap, the one with larger z is on top
    for z_tail, on_top in ((0.3, TAIL_COLOUR), (-0.3, PARTICLE_COLOUR)):
        x = flat.copy()
        x[-1] = [x[0, 0], x[0, 1], z_tail]
        x[0, 2] = 0.0
        env.unwrapped.set_state(x, v)
        frame = env.render()
        col, row = world_to_pixel(frame, x[0], box)
        assert (frame[row, col] == on_top).all()
    env.close()


@needs_pygame
def test_vector_env_renders_one_frame_per_env():
    envs = gym.make_vec(REACH, num_envs=3, render_mode="rgb_array")
    envs.reset(seed=0)
    n = envs.unwrapped.params.n_particles
    heights = (0.3, 1.0, 1.7)
    for i, y in enumerate(heights):
        envs.unwrapped.set_state(i, straight_chain(n, y), np.zeros((n, 2)))
    frames = envs.render()
    assert isinstance(frames, tuple) and len(frames) == 3
    for frame, y in zip(frames, heights, strict=True):
        assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
        for other in heights:
            col, row = world_to_pixel(frame, [-0.2, other], (2.0, 2.0))
            assert has_colour(frame, col, row, PARTICLE_COLOUR) == (other == y), (y, other)
    envs.close()


@needs_pygame
def test_env_pickles_after_rendering():
    env = gym.make(REACH, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    frame = env.render()
    copy = pickle.loads(pickle.dumps(env))
    assert np.array_equal(copy.render(), frame)
    copy.unwrapped.set_state(straight_chain(4, 1.0), np.zeros((4, 2)))
    assert not np.array_equal(copy.render(), frame)
    assert np.array_equal(env.render(), frame)  # the original is untouched
    env.close()
    copy.close()


# --- human -------------------------------------------------------------------------------------

@needs_pygame
def test_human_mode_with_dummy_video_driver(monkeypatch):
    import pygame

    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    env = gym.make(REACH, render_mode="human")
    try:
        env.reset(seed=3)  # opens the window and draws the first frame
        window = pygame.display.get_surface()
        assert window is not None and window.get_size() == (480, 480)
        for _ in range(3):
            obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
            assert np.isfinite(obs).all() and np.isfinite(reward)
        assert env.render() is None
        # the window shows what rgb_array draws for the same state
        shown = pygame.surfarray.array3d(pygame.display.get_surface()).transpose(1, 0, 2)
        twin = gym.make(REACH, render_mode="rgb_array")
        twin.reset(seed=3)  # the same seed draws the same target
        twin.unwrapped.set_state(*env.unwrapped.get_state())
        assert np.array_equal(shown, twin.render())
        twin.close()
    finally:
        env.close()
    assert not pygame.display.get_init()


# --- errors -------------------------------------------------------------------------------------

def test_missing_pygame_raises_dependency_not_installed(monkeypatch):
    monkeypatch.setitem(sys.modules, "pygame", None)  # `import pygame` now raises ImportError
    env = gym.make(REACH, render_mode="rgb_array")
    env.reset(seed=0)
    env.step(env.action_space.sample())  # the env itself runs without pygame
    with pytest.raises(DependencyNotInstalled, match=r'pip install "particle-gym\[render\]"'):
        env.render()
    env.close()


def test_pygame_not_imported_until_rendering():
    code = ("import sys, gymnasium as gym, particle_gym\n"
            "env = gym.make('particle_gym/ChainReach-v0', render_mode='rgb_array')\n"
            "env.reset(seed=0); env.step(env.action_space.sample())\n"
            "print('pygame' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@needs_pygame
def test_renderer_rejects_bad_arguments():
    env = gym.make(REACH)
    batch = env.unwrapped.batch
    with pytest.raises(ValueError, match="render_mode"):
        Renderer(batch, "rgb", 20.0)
    with pytest.raises(ValueError, match="fps"):
        Renderer(batch, "rgb_array", 0.0)
    renderer = Renderer(batch, "rgb_array", 20.0)
    with pytest.raises(ValueError, match=r"env_index must be an integer in \[0, 0\], got 1"):
        renderer.render(1)
    renderer.close()
    env.close()
