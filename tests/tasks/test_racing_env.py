"""The racing task: observation frames, reward terms, terminations, curriculum and resets."""

from __future__ import annotations

import math

import pytest
import torch

from racelab.config import EnvConfig, RangeFactor
from racelab.sim.rotations import quat_from_euler_zyx, quat_to_matrix
from racelab.tasks import RacingEnv, StepTransition
from racelab.tasks.racing_env import reward_progress, tight_pairs


def make_env(n: int = 4, **changes) -> RacingEnv:
    cfg = EnvConfig(num_envs=n)
    cfg.randomization.enabled = False
    for dotted, value in changes.items():
        node = cfg
        *path, last = dotted.split("__")
        for p in path:
            node = getattr(node, p)
        setattr(node, last, value)
    return RacingEnv(cfg, total_iterations=100)


def place(env: RacingEnv, pos, *, quat=(1.0, 0, 0, 0), vel=(0.0, 0, 0), target=0):
    env.sim.set_state([0], pos=torch.as_tensor(pos), quat=torch.as_tensor(quat), lin_vel=torch.as_tensor(vel),
                      ang_vel=torch.zeros(3), motor_speeds=torch.full((4,), env.sim.hover_motor_speed()))
    env.target[0] = target
    env.prev_gate_x[0] = env._gate_frame(env.sim.pos[:1], env.target[:1])[0, 0]
    env.prev_progress[0] = env._progress_measure(slice(0, 1), env.target[:1], env.gates_passed[:1])[0]
    env.episode_length_buf[0] = 200
    env.steps_since_reset[0] = 200


def hover(env: RacingEnv) -> torch.Tensor:
    a = torch.zeros(env.num_envs, 4)
    a[:, 0] = env.sim.vehicle.hover_action()
    return a


def test_observation_against_a_hand_computed_pose():
    env = make_env(1)
    yaw = math.pi / 2  # body x = world +y
    q = quat_from_euler_zyx(torch.tensor([0.0]), torch.tensor([0.0]), torch.tensor([yaw]))[0]
    place(env, (2.0, 1.0, 0.75), quat=q, vel=(0.0, 2.0, 0.5), target=0)
    obs = env._compute_observations()["policy"][0]
    assert obs.shape == (36,)
    assert obs[0:3].tolist() == pytest.approx([2.0, 0.0, 0.5], abs=1e-5)  # body-frame velocity
    assert obs[3:12].tolist() == pytest.approx([0, -1, 0, 1, 0, 0, 0, 0, 1], abs=1e-6)  # R_bw row-major
    # Gate 0 at (2, 3.5, 0.75), ψ = −π/2: its first corner (local (0, +0.5, +0.5)) is world (2.5, 3.5, 1.25),
    # i.e. 2.5 m ahead (body x), 0.5 m to the right (body −y), 0.5 m up.
    assert obs[12:15].tolist() == pytest.approx([2.5, -0.5, 0.5], abs=1e-5)
    # The next gate (1) corners follow at 24:36.
    c = env.gate_corners[1, 0] - torch.tensor([2.0, 1.0, 0.75])
    assert obs[24:27].tolist() == pytest.approx([c[1].item(), -c[0].item(), c[2].item()], abs=1e-5)
    priv = env._compute_observations()["privileged"][0]
    assert priv.tolist()[3:] == pytest.approx([2.0, 1.0, 0.75])


def test_gate_pass_through_the_opening_fires_once_and_advances_the_target():
    env = make_env(1)
    # Gate 0 faces −y (ψ = −π/2): its approach side is y < 3.5 and it is passed moving +y.
    place(env, (2.0, 3.5 - 0.3, 0.75), vel=(0.0, 6.0, 0.0), target=0)
    fired = []
    for _ in range(10):
        _, reward, _, extras = env.step(hover(env))
        fired.append(bool(extras["gate_passed"][0]))
    assert sum(fired) == 1
    assert int(env.target[0]) == 1 and int(env.gates_passed[0]) == 1


@pytest.mark.parametrize(
    ("start", "vel", "expect"),
    [
        ((2.0 + 0.6, 3.2, 0.75), (0.0, 6.0, 0.0), False),  # outside the aperture (|y_g| ≥ 0.5)
        ((2.0, 3.5 - 0.05, 0.75), (0.0, 6.0, 0.0), False),  # already at x_g ≤ 0.1: no crossing
        ((2.0, 3.5 + 0.5, 0.75), (0.0, -6.0, 0.0), False),  # the wrong way
        ((2.0, 3.5 - 0.3, 1.2), (0.0, 6.0, 0.0), True),  # high in the opening, |z_g| = 0.45 < 0.5
    ],
)
def test_crossing_test_edge_cases(start, vel, expect):
    env = make_env(1)
    place(env, start, vel=vel, target=0)
    fired = False
    for _ in range(6):
        _, _, _, extras = env.step(hover(env))
        fired |= bool(extras["gate_passed"][0])
    assert fired is expect


def transition(delta, passed=False, tight=False) -> StepTransition:
    n = len(delta)
    z = torch.zeros(n)
    return StepTransition(passed=torch.tensor([passed] * n), progress_delta=torch.tensor(delta),
                          tight_pair=torch.tensor([tight] * n), speed=z, action_delta_sq=z,
                          crash=torch.zeros(n, dtype=torch.bool), entry=torch.zeros(n, dtype=torch.bool))


def test_progress_clamp_zero_on_pass_and_tight_pair_clip():
    assert reward_progress(transition([2.0, -3.0, 0.2]), clip_tight_pair=True).tolist() == pytest.approx(
        [1.0, -1.0, 0.2])
    assert reward_progress(transition([0.5], passed=True), clip_tight_pair=True).tolist() == [0.0]
    assert reward_progress(transition([-0.3, 0.3], tight=True), clip_tight_pair=True).tolist() == pytest.approx(
        [0.0, 0.3])
    assert reward_progress(transition([-0.3], tight=True), clip_tight_pair=False).tolist() == pytest.approx([-0.3])


def test_global_progress_is_eq_2():
    env = make_env(1)
    place(env, (2.0, 0.5, 0.75), target=0)  # 3 m from gate 0
    g = env._progress_measure(slice(0, 1), env.target[:1], env.gates_passed[:1])
    assert float(g[0]) == pytest.approx(0 + 1 - math.tanh(1.0), abs=1e-5)


def test_reward_is_the_weighted_sum_and_death_overrides_it():
    env = make_env(2)
    place(env, (2.0, 2.0, 1.0), vel=(0.0, 2.0, 0.0), target=0)
    env.sim.set_state([1], pos=torch.tensor([6.0, 0.0, 3.5]), quat=torch.tensor([1.0, 0, 0, 0]))  # too high
    env.episode_length_buf[1] = env.steps_since_reset[1] = 200
    g_before = env.prev_progress[0].clone()
    _, reward, dones, extras = env.step(hover(env))
    g_after = env._progress_measure(slice(0, 1), env.target[:1], env.gates_passed[:1])[0]
    expected = 15.0 * float((g_after - g_before).clamp(-1, 1)) - 0.08
    assert float(reward[0]) == pytest.approx(expected, abs=1e-4)
    assert float(reward[1]) == -80.0 and bool(dones[1]) and not bool(extras["time_outs"][1])


def test_time_out_is_not_a_death():
    env = make_env(1)
    place(env, (6.0, 0.0, 1.5), target=0)
    env.episode_length_buf[0] = env.max_episode_length - 1
    _, reward, dones, extras = env.step(hover(env))
    assert bool(dones[0]) and bool(extras["time_outs"][0])
    assert float(reward[0]) != -80.0
    assert int(env.episode_length_buf[0]) == 0  # auto-reset


def test_ground_after_grace_time_is_a_death_but_not_before():
    env = make_env(2)
    for i in range(2):
        env.sim.set_state([i], pos=torch.tensor([6.0, 0.0, 0.05]), motor_speeds=torch.zeros(4))
    env.steps_since_reset[0] = 10  # 0.2 s: take-off grace
    env.steps_since_reset[1] = 100  # 2 s
    a = hover(env)
    a[:, 0] = -1.0
    _, _, dones, extras = env.step(a)
    assert not bool(dones[0]) and bool(dones[1]) and not bool(extras["time_outs"][1])


def test_crash_count_over_threshold_kills():
    env = make_env(1, termination__crash_threshold=3, termination__z_min=-1.0)  # only the crash rule
    env.sim.set_state([0], pos=torch.tensor([6.0, 0.0, 0.5]))
    env.steps_since_reset[0] = 150  # past the crash warm-up
    a = hover(env)
    a[:, 0] = -1.0
    deaths = []
    for _ in range(40):
        _, _, dones, _ = env.step(a)
        deaths.append(bool(dones[0]))
        if dones[0]:
            break
    assert deaths[-1] and int(env.episode_length_buf[0]) == 0


def test_curriculum_stage_table_iii():
    env = make_env(1)
    table = [(0.0, 1, 1, 1.0), (0.049, 1, 1, 1.0), (0.05, 2, 2, 0.55), (0.2, 3, 4, 0.45), (0.3, 4, 6, 0.40),
             (0.5, 5, 7, 0.35), (1.0, 5, 7, 0.35)]
    for rho, stage, unlocked, p0 in table:
        assert env.curriculum_stage(rho) == (stage, unlocked, p0)
    assert env.midloop_share(0.05) == 0.0 and env.midloop_share(0.10) == 0.0
    assert env.midloop_share(0.175) == pytest.approx(0.15) and env.midloop_share(0.6) == pytest.approx(0.30)


def test_reset_placement_statistics():
    env = make_env(4000)
    env.common_step_counter = 60 * env.num_steps_per_env  # ρ = 0.6: stage 5, mid-loop share 30 %
    ids = torch.arange(env.num_envs)
    env.reset_idx(ids)
    kind = env.reset_kind
    assert (kind == 2).float().mean().item() == pytest.approx(0.30, abs=0.03)
    non_loop = kind != 2
    take_off = (env.target == 0) & non_loop
    assert take_off.float().sum().item() / non_loop.float().sum().item() == pytest.approx(0.35, abs=0.03)
    # Gate starts: 0.5–3 m behind the gate along its normal, |lateral| ≤ 1 m.
    gates = env.target[kind == 1]
    local = env._gate_frame(env.sim.pos[kind == 1], gates)
    assert local[:, 0].min() >= 0.5 - 1e-4 and local[:, 0].max() <= 3.0 + 1e-4
    assert local[:, 1].abs().max() <= 1.0 + 1e-4 and local[:, 2].abs().max() <= 0.3 + 1e-4
    assert set(gates.unique().tolist()) == set(range(1, 7))
    # Take-off starts are on the ground; gate starts fly toward their gate at 1.5–4 m/s.
    assert torch.allclose(env.sim.pos[take_off][:, 2], torch.tensor(0.05))
    v_along = -(env.sim.lin_vel[kind == 1] * env.gate_normals[gates]).sum(1)
    assert v_along.min() >= 1.5 - 1e-4 and v_along.max() <= 4.0 + 1e-4
    # Mid-loop starts target gate 3 at 0.65–2.45 m height.
    loop_z = env.sim.pos[kind == 2][:, 2]
    assert (env.target[kind == 2] == 3).all() and loop_z.min() >= 0.65 - 1e-4 and loop_z.max() <= 2.45 + 1e-4


def test_tight_pair_detection():
    env = make_env(1)
    assert tight_pairs(env.gate_pos, env.gate_normals) == [3]


def test_domain_randomisation_ranges():
    cfg = EnvConfig(num_envs=2000)
    env = RacingEnv(cfg)
    tw = env.sim.params.thrust_to_weight
    assert tw.min() >= 3.15 * 0.95 - 1e-5 and tw.max() <= 3.15 * 1.05 + 1e-5 and tw.std() > 0.01
    kd = env.sim.params.kd[:, 0] / 2.5
    assert kd.min() >= 0.7 - 1e-5 and kd.max() <= 1.3 + 1e-5
    assert torch.equal(env.sim.params.kd[:, 0], env.sim.params.kd[:, 1])  # roll and pitch share a draw


def test_a_payload_range_draws_the_mass_after_the_table_iv_factors():
    plain = RacingEnv(EnvConfig(num_envs=500), seed=3)
    cfg = EnvConfig(num_envs=500)
    cfg.randomization.mass = RangeFactor(low=0.95, high=1.05)
    payload = RacingEnv(cfg, seed=3)
    nominal = torch.tensor(1.0 / plain.sim.vehicle.mass, dtype=torch.float32)
    assert torch.equal(plain.sim.params.inv_mass, nominal.expand(500))  # off by default, bit for bit nominal
    for name, values in plain.sim.params.fields().items():
        if name != "inv_mass":
            assert torch.equal(values, payload.sim.params.fields()[name]), name
    factor = payload.sim.params.mass / payload.sim.vehicle.mass
    assert factor.min() >= 0.95 - 1e-6 and factor.max() <= 1.05 + 1e-6 and factor.std() > 0.02


def test_random_actions_keep_everything_finite():
    env = make_env(32)
    g = torch.Generator().manual_seed(0)
    for _ in range(200):
        obs, rew, dones, extras = env.step(torch.rand(32, 4, generator=g) * 2 - 1)
        assert torch.isfinite(obs["policy"]).all() and torch.isfinite(rew).all()
    assert obs["policy"].shape == (32, 36) and obs["privileged"].shape == (32, 6)


def test_kernel_state_agrees_with_the_torch_geometry():
    """The step kernel's gate-frame x and progress G equal the torch helpers on the post-step state."""
    env = make_env(64)
    g = torch.Generator().manual_seed(1)
    for _ in range(80):
        env.step(torch.rand(64, 4, generator=g) * 2 - 1)
        fresh = env.episode_length_buf > 0  # not reset this step
        local = env._gate_frame(env.sim.pos, env.target)
        torch.testing.assert_close(env.prev_gate_x[fresh], local[fresh, 0], atol=1e-4, rtol=1e-4)
        progress = env._progress_measure(slice(None), env.target, env.gates_passed)
        torch.testing.assert_close(env.prev_progress[fresh], progress[fresh], atol=1e-4, rtol=1e-4)


def test_reset_attitudes_face_the_gate_and_follow_the_loop():
    env = make_env(2000)
    env.common_step_counter = 60 * env.num_steps_per_env
    env.reset_idx(torch.arange(env.num_envs))
    rot = quat_to_matrix(env.sim.quat)
    body_x = rot[:, :, 0]
    loop = env.reset_kind == 2
    v = env.sim.lin_vel[loop]
    fast = v.norm(dim=1) > 0.1
    cos = (body_x[loop][fast] * v[fast]).sum(1) / v[fast].norm(dim=1)
    assert cos.min() > 0.999  # mid-loop: flying along body x
    gate = env.reset_kind == 1
    facing = -(body_x[gate] * env.gate_normals[env.target[gate].long()]).sum(1)
    assert facing.min() > math.cos(0.45)  # gate starts: body x toward the gate within the noise
    assert torch.allclose(env.sim.quat.norm(dim=1), torch.ones(env.num_envs), atol=1e-5)


def test_a_random_episode_clock_keeps_the_take_off_grace():
    """rsl-rl's init_at_random_ep_len moves the time-out clock; a ground start must still get its grace."""
    env = make_env(8)
    env.episode_length_buf = torch.full((8,), 1000, dtype=torch.int32)  # what the runner assigns
    _, _, dones, _ = env.step(hover(env))
    assert not dones.any() and int(env.episode_length_buf[0]) == 1001
    assert int(env.steps_since_reset[0]) == 1
