"""Watching episodes: the env's drawing follows the cart and survives copies, Gymnasium's
RecordVideo works with the ``render`` extra, and ``riskmpc replay`` draws a stored episode."""

from __future__ import annotations

import copy
import pickle

import gymnasium as gym
import numpy as np
import pytest

import riskmpc.envs

pytestmark = pytest.mark.toy_agents  # its runs use toy agents only (conftest.py)

pytest.importorskip("pygame")


def _cart_columns(frame: np.ndarray) -> np.ndarray:
    """Pixel columns of the (black) cart on the track row of a 400 x 600 frame."""
    row = frame[frame.shape[0] // 2 + 12]  # below the track and its metre ticks
    return np.flatnonzero(row.sum(axis=-1) == 0)


@pytest.mark.parametrize("p", [0.0, 3.5, -7.0])
def test_the_cart_stays_in_the_frame_beyond_the_track_shown(p):
    env = gym.make(riskmpc.envs.ENV_ID, render_mode="rgb_array")
    env.reset(seed=0, options={"initial_state": (p, 0.0, 0.0, 0.0)})
    cols = _cart_columns(env.render())
    assert cols.size >= 40  # the whole cart (50 px wide) is drawn
    assert cols.min() >= 0.6 / 4.8 * 600 - 26 and cols.max() <= 600 - 0.6 / 4.8 * 600 + 26


def test_env_pickles_and_deep_copies_after_render():
    env = gym.make(riskmpc.envs.ENV_ID, render_mode="rgb_array")
    env.reset(seed=1, options={"initial_state": (4.0, 0.0, 1.0, 0.0)})
    frame = env.render()
    for twin in (copy.deepcopy(env), pickle.loads(pickle.dumps(env))):
        np.testing.assert_array_equal(twin.render(), frame)  # same state, same view
        twin.step(np.array([1.0]))
    np.testing.assert_array_equal(env.render(), frame)  # the original is untouched


def test_record_video_works_with_the_render_extra(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(gym.make(riskmpc.envs.ENV_ID, render_mode="rgb_array", max_episode_steps=8),
                      str(tmp_path / "videos"), episode_trigger=lambda e: True)
    env.reset(seed=0)
    done = False
    while not done:
        *_, terminated, truncated, _ = env.step(env.action_space.sample())
        done = terminated or truncated
    env.close()
    (video,) = (tmp_path / "videos").glob("*.mp4")
    assert video.stat().st_size > 0


def test_replay_draws_a_stored_episode(tmp_path, capsys):
    Image = pytest.importorskip("PIL.Image")
    from riskmpc.evaluation.cli import main

    preset = tmp_path / "tiny.toml"
    preset.write_text("max_steps = 6\n[env]\nparams = [0.2, 0.5]\n")
    run = tmp_path / "run"
    assert main(["evaluate", str(preset), "--agents", "random", "--episodes", "1",
                 "--backend", "serial", "--no-figures", "--out", str(run), "-q"]) == 0
    out = tmp_path / "episode.gif"
    assert main(["replay", str(run), "--agent", "random", "--episode", "0", "--out", str(out)]) == 0
    with Image.open(out) as gif:
        assert gif.n_frames == 7 and gif.size == (860, 400)  # x_0 .. x_6, cart + panel
    capsys.readouterr()
    assert main(["replay", str(run), "--agent", "random", "--episode", "3", "--out", str(out)]) == 2
    assert "no episode 3 of agent 'random'" in capsys.readouterr().err
    assert main(["replay", str(run), "--agent", "random", "--out", str(tmp_path / "a.avi")]) == 2


def test_replay_without_pygame_is_one_line(tmp_path, capsys, monkeypatch):
    from gymnasium.error import DependencyNotInstalled

    from riskmpc.envs import rendering
    from riskmpc.evaluation.cli import main

    preset = tmp_path / "tiny.toml"
    preset.write_text("max_steps = 3\n[env]\nparams = [0.2, 0.5]\n")
    assert main(["evaluate", str(preset), "--agents", "random", "--episodes", "1", "--backend",
                 "serial", "--no-figures", "--out", str(tmp_path / "run"), "-q"]) == 0

    def missing(self, *args, **kwargs):
        raise DependencyNotInstalled('pygame is not installed; pip install "riskmpc[render]"')

    monkeypatch.setattr(rendering.CartPoleRenderer, "__init__", missing)
    capsys.readouterr()
    assert main(["replay", str(tmp_path / "run"), "--agent", "random",
                 "--out", str(tmp_path / "e.gif")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "riskmpc[render]" in err and "Traceback" not in err


def test_replay_draws_the_pole_of_each_step_under_a_schedule(tmp_path, monkeypatch):
    """With a param_schedule the replay draws each frame's pole with the length in force."""
    pytest.importorskip("PIL.Image")
    from riskmpc.envs.rendering import CartPoleRenderer
    from riskmpc.evaluation.cli import main

    preset = tmp_path / "tiny.toml"
    preset.write_text("max_steps = 6\n[env]\nparams = [0.2, 0.5]\n"
                      "param_schedule = [[0.15, [0.2, 1.0]]]\n")
    run = tmp_path / "run"
    assert main(["evaluate", str(preset), "--agents", "random", "--episodes", "1",
                 "--backend", "serial", "--no-figures", "--out", str(run), "-q"]) == 0
    lengths: list[float] = []
    draw = CartPoleRenderer.draw

    def recorded(self, state, length):
        lengths.append(length)
        return draw(self, state, length)

    monkeypatch.setattr(CartPoleRenderer, "draw", recorded)
    assert main(["replay", str(run), "--agent", "random", "--out", str(tmp_path / "e.gif")]) == 0
    assert lengths == [0.5, 0.5, 0.5, 1.0, 1.0, 1.0, 1.0]  # x_0 .. x_6; the change at step 3


def test_the_replay_writer_streams_frames_that_read_back_exactly(tmp_path):
    """The GIF is written frame by frame (a generator is consumed once, lazily); it reads
    back with every frame's pixels, the frame time and the loop."""
    Image = pytest.importorskip("PIL.Image")
    from riskmpc.evaluation.report import replay

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, size=(40, 60, 3), dtype=np.uint8) for _ in range(5)]
    frames[2][:] = 255  # a plain frame among noisy ones
    made = []

    def generate():
        for frame in frames:
            made.append(len(made))
            yield frame

    out = tmp_path / "x.gif"
    assert replay.write(generate(), out, fps=20) == 5 and made == [0, 1, 2, 3, 4]
    with Image.open(out) as gif:
        assert gif.n_frames == 5 and gif.info["loop"] == 0
        for k, frame in enumerate(frames):
            gif.seek(k)
            assert gif.info["duration"] == 50
            want = Image.fromarray(frame).convert("P", palette=Image.Palette.ADAPTIVE)
            assert np.array_equal(np.asarray(gif.convert("RGB")), np.asarray(want.convert("RGB")))
