"""The racer's own promises beyond tests/games/test_games_common.py: the sensors read the circuit
and the obstacles correctly, crashes and leaving the track are reported and survivable, the
reward is the distance raced, the paper's 5 s window score, the ramped key map, the batched env's
equivalence to single envs, and drivers that keep their lane, slow for turns and pass obstacles."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest

from games import GAMES
from games.racer import (
    EPISODE_STEPS,
    FPS,
    KEY_BRAKE_RAMP,
    KEY_STEER_RAMP,
    KEY_STEER_RETURN,
    KEY_THROTTLE_RAMP,
    NEAREST_OBSTACLE_BEHIND_M,
    OBS_ANGLE,
    OBS_CURVATURE,
    OBS_EDGE_RANGES,
    OBS_NEAREST_AHEAD,
    OBS_NEAREST_SIDE,
    OBS_OBSTACLE_SECTORS,
    OBS_RANGE_AHEAD,
    OBS_SPEED_FORWARD,
    OBS_TRACK_POSITION,
    OBSERVATION_SIZE,
    RANGE_FINDER_ANGLES_DEG,
    SCORE_WINDOW_STEPS,
    SPEED_SCALE,
    RacerEnv,
    RacerKeyMap,
    RacerVectorEnv,
    score,
)
from games.racer.track import HALF_WIDTH_M, RANGE_MAX_M, load_track


def _steer_towards(
    observation: np.ndarray, lateral_m: float, speed_m_s: float = 40.0
) -> np.ndarray:
    """A plain proportional driver steering toward a lateral offset at about a given speed."""
    lateral = observation[OBS_TRACK_POSITION] * HALF_WIDTH_M
    heading_error = observation[OBS_ANGLE] * math.pi
    steering = 0.3 * (lateral_m - lateral) - 2.0 * heading_error
    pedal = 0.5 * (speed_m_s - observation[OBS_SPEED_FORWARD] * SPEED_SCALE)
    return np.clip([steering, pedal], -1, 1).astype(np.float32)


def _nearest_ahead(obstacles: np.ndarray) -> int:
    return int(np.argmin(np.where(obstacles[:, 0] > 0, obstacles[:, 0], np.inf)))


def test_spaces_metadata_and_registration() -> None:
    spec = GAMES["racer"]
    env = gym.make(spec.env_id)
    assert env.observation_space.shape == (65,)
    assert env.observation_space.dtype == np.float32
    assert env.action_space == gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    assert env.metadata["render_fps"] == FPS == spec.fps
    assert spec.duration_s * spec.fps == EPISODE_STEPS
    assert spec.info_keys == ("incident",)
    assert set(spec.bots) == {"humanlike", "fast"}
    vector = gym.make_vec(spec.env_id, num_envs=2, vectorization_mode="vector_entry_point")
    assert isinstance(vector.unwrapped, RacerVectorEnv)
    assert vector.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP


def test_start_on_the_centreline_with_symmetric_side_ranges() -> None:
    observation, info = RacerEnv().reset(seed=0)
    assert observation[OBS_ANGLE] == pytest.approx(0.0, abs=1e-3)
    assert observation[OBS_TRACK_POSITION] == pytest.approx(0.0, abs=1e-3)
    assert observation[OBS_SPEED_FORWARD] == 0.0
    side_left, side_right = observation[OBS_EDGE_RANGES][0], observation[OBS_EDGE_RANGES][-1]
    assert side_left * RANGE_MAX_M == pytest.approx(HALF_WIDTH_M, abs=0.3)
    assert side_right * RANGE_MAX_M == pytest.approx(HALF_WIDTH_M, abs=0.3)
    assert RANGE_FINDER_ANGLES_DEG[OBS_RANGE_AHEAD - OBS_EDGE_RANGES.start] == 0
    straight_ahead = observation[OBS_RANGE_AHEAD]
    assert straight_ahead * RANGE_MAX_M > 50.0  # the start straight
    assert not info["incident"] and info["distance"] == 0.0
    assert info["obstacles"].shape == (8, 2)


def test_obstacles_are_seeded_on_the_track_and_clear_of_the_start() -> None:
    env = RacerEnv()
    placements = [env.reset(seed=seed)[1]["obstacles"] for seed in range(5)]
    for obstacles in placements:
        ahead, lateral = obstacles[:, 0], obstacles[:, 1]
        assert np.all(np.abs(lateral) <= 4.0)
        arc = np.mod(ahead, load_track().length)
        assert np.all(arc >= 80.0)
        assert np.all(np.diff(np.sort(arc)) > 20.0)
    assert not np.array_equal(placements[0], placements[1])
    np.testing.assert_array_equal(env.reset(seed=0)[1]["obstacles"], placements[0])


def test_edge_range_table_matches_brute_force_ray_marching() -> None:
    track = load_track()
    rng = np.random.default_rng(0)
    count = 300
    arc = rng.uniform(0, track.length, count)
    lateral = rng.uniform(-HALF_WIDTH_M + 0.2, HALF_WIDTH_M - 0.2, count)
    relative = rng.uniform(-np.pi, np.pi, count)
    table = track.edge_ranges(arc, lateral, relative[:, None])[:, 0]

    sample = np.rint(arc / 0.5).astype(int) % track.samples
    start = track.centre[sample] + lateral[:, None] * track.normal[sample]
    angle = track.heading[sample] + relative
    direction = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    marched = np.full(count, RANGE_MAX_M)
    step = 0.05
    for distance in np.arange(step, RANGE_MAX_M, step):
        point = start + distance * direction
        left = track.distance_field(point[:, 0], point[:, 1]) < 0
        marched = np.where(left & (marched == RANGE_MAX_M), distance, marched)
    error = np.abs(table - marched)
    assert np.median(error) < 0.25
    assert np.quantile(error, 0.9) < 1.5


def test_driving_into_an_obstacle_crashes_stops_the_car_and_lets_it_go_on() -> None:
    env = RacerEnv()
    observation, info = env.reset(seed=3)
    target = float(info["obstacles"][_nearest_ahead(info["obstacles"]), 1])
    sensed_ahead = []
    for _ in range(EPISODE_STEPS):
        observation, reward, _, _, info = env.step(_steer_towards(observation, target))
        if info["crashed"]:
            break
        ahead = float(info["obstacles"][_nearest_ahead(info["obstacles"]), 0])
        sensed_ahead.append((ahead, float(observation[OBS_OBSTACLE_SECTORS][16:20].min())))
    else:
        pytest.fail("aiming at a stationary car never crashed into it")
    assert info["incident"]
    assert observation[OBS_SPEED_FORWARD] == 0.0
    # Far from it, the front sectors read the obstacle's distance (centre to centre).
    far = [(ahead, sensed) for ahead, sensed in sensed_ahead if 20 < ahead < 60]
    assert far
    for ahead, sensed in far:
        assert sensed * RANGE_MAX_M == pytest.approx(ahead, abs=3.0)
    # The car was pushed clear and stopped: it can back off (the brake reverses from standstill),
    # steer away and drive on.
    distance_at_crash = info["distance"]
    for _ in range(20):
        observation, reward, _, _, info = env.step(np.array([0.0, -1.0], np.float32))
    assert observation[OBS_SPEED_FORWARD] < 0.0 and reward < 0.0
    away = -3.0 if target > 0 else 3.0
    for _ in range(120):
        observation, _, _, _, info = env.step(_steer_towards(observation, target + away))
    assert not info["incident"]
    assert info["distance"] > distance_at_crash + 20.0


def test_leaving_the_track_is_reported_unrewarded_and_recoverable() -> None:
    env = RacerEnv()
    observation, _ = env.reset(seed=0)
    for _ in range(60):
        observation, _, _, _, info = env.step(np.array([0.0, 1.0], np.float32))
    off_rewards = []
    for _ in range(150):
        observation, reward, terminated, _, info = env.step(np.array([1.0, 1.0], np.float32))
        assert not terminated
        if info["off_track"]:
            assert info["incident"]
            assert np.all(observation[OBS_EDGE_RANGES] == -1.0)
            assert observation[OBS_TRACK_POSITION] > 1.0
            off_rewards.append(reward)
            if len(off_rewards) == 15:
                break
    assert len(off_rewards) == 15, "full right lock at speed never left the track"
    assert max(off_rewards) <= 0.0
    for _ in range(150):
        observation, reward, _, _, info = env.step(_steer_towards(observation, 0.0, 8.0))
    assert not info["off_track"]
    assert reward > 0.0


def test_reward_is_the_distance_raced_and_sums_to_info_distance() -> None:
    env = RacerEnv()
    observation, _ = env.reset(seed=1)
    total = 0.0
    speeds = []
    for _ in range(90):
        observation, reward, _, _, info = env.step(_steer_towards(observation, 0.0))
        speeds.append(observation[OBS_SPEED_FORWARD] * SPEED_SCALE)
        total += reward
        # On the start straight the car's path is the centreline: reward = speed × step.
        assert reward == pytest.approx(speeds[-1] / FPS, rel=0.05, abs=0.01)
    assert info["distance"] == pytest.approx(total)
    assert total > 25.0


def test_episode_truncates_after_60_seconds_and_never_terminates() -> None:
    env = RacerEnv()
    env.reset(seed=0)
    for step in range(1, EPISODE_STEPS + 1):
        _, _, terminated, truncated, _ = env.step(np.array([0.3, 0.5], np.float32))
        assert not terminated
        assert truncated == (step == EPISODE_STEPS)


def test_score_averages_windows_and_zeroes_a_window_with_an_incident() -> None:
    window = SCORE_WINDOW_STEPS
    rewards = [1.0] * window + [2.0] * window + [3.0] * window + [5.0] * (window // 2)
    infos = [{"incident": False} for _ in rewards]
    assert score(rewards, infos) == pytest.approx((window + 2 * window + 3 * window) / 3)
    infos[window + 7] = {"incident": True}
    assert score(rewards, infos) == pytest.approx((window + 3 * window) / 3)
    assert score(rewards[: window - 1], infos[: window - 1]) == 0.0
    with pytest.raises(ValueError, match="rewards"):
        score(rewards, infos[:-1])


def test_key_map_ramps_held_keys_and_decays_on_release() -> None:
    key_map = RacerKeyMap()
    for step in range(1, 4):
        steering, pedal = key_map(frozenset({"ArrowRight", "ArrowUp"}))
        assert steering == pytest.approx(step * KEY_STEER_RAMP / FPS)
        assert pedal == pytest.approx(step * KEY_THROTTLE_RAMP / FPS)
    for _ in range(30):
        steering, _ = key_map(frozenset({"d"}))
    assert steering == pytest.approx(1.0)
    steering, pedal = key_map(frozenset({"s"}))
    assert steering == pytest.approx(1.0 - KEY_STEER_RETURN / FPS)
    assert pedal == pytest.approx(-KEY_BRAKE_RAMP / FPS)  # the pedal had returned to 0
    steering, _ = key_map(frozenset({"ArrowLeft", "ArrowRight"}))  # opposite keys cancel
    assert steering == pytest.approx(1.0 - 2 * KEY_STEER_RETURN / FPS)
    for _ in range(30):
        steering, pedal = key_map(frozenset({"A", "ArrowDown"}))
    assert (steering, pedal) == (pytest.approx(-1.0), pytest.approx(-1.0))
    key_map.reset()
    assert tuple(key_map(frozenset())) == (0.0, 0.0)


def test_key_map_takes_gamepad_axes_as_they_are() -> None:
    key_map = RacerKeyMap()
    np.testing.assert_allclose(key_map(frozenset(), axes=[0.25, -0.5]), [0.25, -0.5])
    np.testing.assert_allclose(key_map(frozenset({"ArrowUp"}), axes=(3.0, -2.0)), [1.0, -1.0])
    # Keys pick up smoothly from where the stick left the ramp.
    steering, _ = key_map(frozenset())
    assert steering == pytest.approx(1.0 - KEY_STEER_RETURN / FPS)
    for bad in ([0.1], [0.1, 0.2, 0.3], [float("nan"), 0.0], [0.0, float("inf")]):
        with pytest.raises(ValueError, match="axes"):
            key_map(frozenset(), axes=bad)


def test_bad_actions_are_rejected_with_a_clear_error() -> None:
    env = RacerEnv()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="steering, pedal"):
        env.step(np.array([0.0, float("nan")]))
    with pytest.raises(ValueError, match="steering, pedal"):
        env.step(np.zeros(3))
    vector = RacerVectorEnv(2)
    vector.reset(seed=0)
    with pytest.raises(ValueError, match=r"\(2, 2\)"):
        vector.step(np.zeros((3, 2)))


def test_vector_env_matches_single_envs_through_autoreset() -> None:
    cars = 3
    batched = gym.make_vec(
        "humanlike/Racer-v0", num_envs=cars, vectorization_mode="vector_entry_point"
    )
    single = gym.vector.SyncVectorEnv([RacerEnv for _ in range(cars)])
    first, first_info = batched.reset(seed=11)
    second, second_info = single.reset(seed=11)
    np.testing.assert_array_equal(first, second)
    rng = np.random.default_rng(0)
    keys = ("incident", "crashed", "off_track", "distance", "obstacles")
    resets = 0
    for _ in range(EPISODE_STEPS + 5):
        actions = rng.uniform([-1.0, 0.2], [1.0, 1.0], (cars, 2)).astype(np.float32)
        got, expected = batched.step(actions), single.step(actions)
        for got_part, expected_part in zip(got[:4], expected[:4], strict=True):
            np.testing.assert_array_equal(got_part, expected_part)
        for key in keys:
            np.testing.assert_array_equal(got[4][key], expected[4][key])
        resets += int(got[3].any())
    assert resets == 1


def test_humanlike_driver_keeps_its_lane_slows_for_turns_and_passes_obstacles() -> None:
    spec = GAMES["racer"]
    results = {}
    for name in ("humanlike", "fast"):
        env, bot, key_map = spec.make_play_env(), spec.bots[name](), spec.make_key_map()
        observation, info = env.reset(seed=5)
        bot.reset(seed=5)
        rewards, infos, corner_speeds, straight_speeds, lateral = [], [], [], [], []
        for _ in range(EPISODE_STEPS):
            observation, reward, _, truncated, info = env.step(
                key_map(bot.held_keys(observation, info))
            )
            assert env.observation_space.contains(observation)
            rewards.append(reward)
            infos.append(info)
            curvature = abs(observation[OBS_CURVATURE][0])
            speed = observation[OBS_SPEED_FORWARD] * SPEED_SCALE
            if curvature > 0.4:
                corner_speeds.append(speed)
            elif curvature < 0.05:
                straight_speeds.append(speed)
            lateral.append(observation[OBS_TRACK_POSITION])
        assert truncated
        results[name] = score(rewards, infos)
        crashes = sum(step_info["crashed"] for step_info in infos)
        assert crashes <= 2, f"{name} crashed {crashes} times"
        assert sum(step_info["off_track"] for step_info in infos) <= 30
        assert info["distance"] > 1000.0  # past most of the 8 obstacles of the lap
        assert np.mean(corner_speeds) < 0.8 * np.mean(straight_speeds)
        assert np.max(np.abs(lateral)) < 1.0
        env.close()
    assert 0.6 * results["fast"] < results["humanlike"] < results["fast"]


def test_frame_shows_the_car_in_the_middle_and_follows_it() -> None:
    env = RacerEnv(render_mode="rgb_array")
    observation, _ = env.reset(seed=0)
    first = env.render()
    assert first.shape == (240, 320, 3) and first.dtype == np.uint8
    centre = first[100:140, 140:180].reshape(-1, 3).astype(int)
    red = (centre[:, 0] > 150) & (centre[:, 1] < 80) & (centre[:, 2] < 80)
    assert red.sum() > 20  # the player's red car
    for _ in range(60):
        observation, *_ = env.step(_steer_towards(observation, 0.0))
    assert not np.array_equal(env.render(), first)


def test_staggered_reset_spreads_the_cars_clocks_from_the_start_line() -> None:
    cars = 4
    batched = gym.make_vec(
        "humanlike/Racer-v0", num_envs=cars, vectorization_mode="vector_entry_point"
    )
    assert batched.metadata["staggered_reset"]
    plain, _ = gym.make_vec(
        "humanlike/Racer-v0", num_envs=cars, vectorization_mode="vector_entry_point"
    ).reset(seed=3)
    staggered, _ = batched.reset(seed=3, options={"stagger": True})
    np.testing.assert_array_equal(staggered, plain)  # every car still starts on the start line
    truncations: dict[int, list[int]] = {car: [] for car in range(cars)}
    for step in range(1, 2 * EPISODE_STEPS + 2):
        _, _, terminated, truncated, _ = batched.step(np.zeros((cars, 2), np.float32))
        assert not terminated.any()
        for car in np.flatnonzero(truncated):
            truncations[car].append(step)
    # Car i's first episode is cut short by i/N of 60 s; after it (and the reset step) every
    # episode lasts the full 60 s, so the cars stay evenly spread over the episode's clock.
    for car, steps in truncations.items():
        first = EPISODE_STEPS - car * EPISODE_STEPS // cars
        assert steps[:2] == [first, first + 1 + EPISODE_STEPS]
    with pytest.raises(ValueError, match="unknown reset options \\['spread'\\]"):
        batched.reset(seed=3, options={"spread": True})


def test_nearest_obstacles_append_what_the_scripted_driver_sees() -> None:
    """K = 2 appends (arc distance ahead / 200 m, lateral offset from the car / 6 m) of the two
    nearest stationary cars from 6 m behind to 200 m ahead, nearest first, (1, 0) for a missing
    one; the first 65 features are the plain env's."""
    plain = gym.make("humanlike/Racer-v0")
    extended = gym.make("humanlike/Racer-v0", nearest_obstacles=2)
    assert extended.observation_space.shape == (69,)
    observation, info = extended.reset(seed=5)
    plain_observation, _ = plain.reset(seed=5)
    rng = np.random.default_rng(1)
    missing_seen = found_seen = 0
    for _ in range(600):
        assert extended.observation_space.contains(observation)
        np.testing.assert_array_equal(observation[:OBSERVATION_SIZE], plain_observation)
        ahead, side = info["obstacles"][:, 0], info["obstacles"][:, 1]
        near = np.flatnonzero((ahead > -NEAREST_OBSTACLE_BEHIND_M) & (ahead < RANGE_MAX_M))
        near = near[np.argsort(ahead[near])]
        car_lateral = observation[OBS_TRACK_POSITION] * HALF_WIDTH_M
        for slot in range(2):
            distance = observation[OBS_NEAREST_AHEAD][slot]
            offset = observation[OBS_NEAREST_SIDE][slot]
            if slot < len(near):
                found_seen += 1
                obstacle = near[slot]
                assert distance == pytest.approx(max(ahead[obstacle], 0.0) / RANGE_MAX_M, abs=1e-5)
                expected = np.clip((side[obstacle] - car_lateral) / HALF_WIDTH_M, -2.0, 2.0)
                assert offset == pytest.approx(expected, abs=1e-4)
            else:
                missing_seen += 1
                assert (distance, offset) == (1.0, 0.0)
        action = _steer_towards(observation, rng.uniform(-3.0, 3.0), 25.0)
        observation, _, _, _, info = extended.step(action)
        plain_observation, *_ = plain.step(action)
    assert found_seen > 0 and missing_seen > 0


def test_nearest_obstacles_batched_match_single_envs_and_bad_counts_are_refused() -> None:
    batched = gym.make_vec(
        "humanlike/Racer-v0", num_envs=2, vectorization_mode="vector_entry_point",
        nearest_obstacles=3,
    )  # fmt: skip
    single = gym.vector.SyncVectorEnv([lambda: RacerEnv(nearest_obstacles=3) for _ in range(2)])
    assert batched.single_observation_space == single.single_observation_space
    np.testing.assert_array_equal(batched.reset(seed=3)[0], single.reset(seed=3)[0])
    actions = np.tile(np.float32([0.05, 1.0]), (2, 1))
    for _ in range(200):
        np.testing.assert_array_equal(batched.step(actions)[0], single.step(actions)[0])
    for count in (-1, 9):
        with pytest.raises(ValueError, match="nearest_obstacles must be in \\[0, 8\\]"):
            RacerEnv(nearest_obstacles=count)
