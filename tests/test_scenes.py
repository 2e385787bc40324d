"""Named benchmark scenes and the deadlock resolution option (issue 13)."""

from __future__ import annotations

import numpy as np
import pytest

from cbf_marl.montecarlo import run_trial
from cbf_marl.params import scaled_params
from cbf_marl.policies import POLICIES, make_policy
from cbf_marl.policies.deadlock import DeadlockResolution
from cbf_marl.policies.nominal import make_nominal
from cbf_marl.scenarios import sample_trials
from cbf_marl.scenes import SCENE_N_RANGE, SCENES, named_scenario, scene_trials


@pytest.mark.parametrize("name", list(SCENES))
def test_every_scene_is_valid_over_its_n_range(name):
    lo, hi = SCENE_N_RANGE[name]
    for n in range(lo, hi + 1):
        for seed in (0, 1):
            sc = named_scenario(name, n, seed=seed)
            assert sc.n_agents == n
            sc.validate(scaled_params(n))  # inside the arena, no overlaps, clear of obstacles
    with pytest.raises(ValueError, match=f"n_agents for scene '{name}' must be an integer in"):
        named_scenario(name, hi + 1)


def test_scene_geometry():
    sc = named_scenario("antipodal", 8, jitter=0.0)
    np.testing.assert_allclose(sc.goals, -sc.starts)
    sc = named_scenario("swap", 6, jitter=0.0)
    np.testing.assert_allclose(sc.goals, sc.starts * [-1, 1])
    door = named_scenario("doorway", 4, jitter=0.0)
    obst = door.obstacles
    assert np.all(obst[:, 0] == 0.0)
    gap = np.min(np.abs(obst[:, 1]) - obst[:, 2]) * 2  # free width between the surfaces
    r0 = scaled_params(4).agent_radius
    assert 2 * r0 < gap < 4 * r0  # one agent fits, two side by side do not
    assert np.all(np.sign(door.starts[:, 0]) == -np.sign(door.goals[:, 0]))  # through the wall
    rnd = named_scenario("obstacles", 5, seed=3)
    assert rnd.n_obstacles == 4
    np.testing.assert_array_equal(rnd.obstacles, named_scenario("obstacles", 5, seed=3).obstacles)


def test_jitter_is_seeded_small_and_per_trial():
    exact = named_scenario("antipodal", 8, jitter=0.0)
    a, b = scene_trials("antipodal", 2, seed=0, n_agents=8)
    assert np.abs(a.starts - exact.starts).max() <= 0.1
    assert not np.allclose(a.starts, b.starts)
    np.testing.assert_array_equal(
        a.starts, scene_trials("antipodal", 1, seed=0, n_agents=8)[0].starts
    )
    with pytest.raises(ValueError, match="unknown scenario 'nope'; known scenarios: fig4, fig5"):
        named_scenario("nope")
    with pytest.raises(ValueError, match="jitter must be in"):
        named_scenario("swap", 4, jitter=-1.0)


def test_deadlock_resolution_only_acts_on_a_stalled_agent():
    dr = DeadlockResolution(dt=0.05)
    dr.reset(2)
    u0 = np.array([[1.0, 0.0], [1.0, 0.0]])
    moving = np.array([[0.5, 0.0], [0.0, 0.0]])  # agent 1 still, agent 0 moving
    for _ in range(dr._n_stall - 1):
        assert dr(moving, u0) is u0  # not stalled long enough yet: untouched
    out = dr(moving, u0)
    np.testing.assert_array_equal(out[0], u0[0])
    np.testing.assert_allclose(out[1], [0.0, -1.0], atol=1e-12)  # right-hand: clockwise 90 deg
    at_goal = np.zeros((2, 2))  # still and the nominal is ~0: at the goal, never stalled
    dr.reset(2)
    for _ in range(100):
        assert dr(np.zeros((2, 2)), at_goal) is at_goal


def _longest_stall(res, sc, params, dr):
    """Longest run of samples in which some agent is still (|v_i| < stall_speed) while its own
    LQR nominal asks to move (|u_0i| > stall_accel), from the recorded trajectory alone (not
    from the resolver's counters)."""
    lqr = make_nominal("lqr", params)
    lqr.reset(sc.goals)
    a_prev = np.zeros_like(res.v[0])
    best = 0
    run = np.zeros(sc.n_agents, dtype=int)
    for k in range(res.u.shape[0]):
        u0 = lqr(res.p[k], res.v[k], a_prev)
        still = (np.linalg.norm(res.v[k], axis=1) < dr.stall_speed) & (
            np.linalg.norm(u0, axis=1) > dr.stall_accel
        )
        run = np.where(still, run + 1, 0)
        best = max(best, int(run.max()))
        a_prev = res.u[k]
    return best


@pytest.mark.parametrize("policy", list(POLICIES))
def test_deadlock_resolution_changes_nothing_when_no_agent_stalls(policy):
    """Where no agent stalls (checked on the trajectory, independently of the resolver), the
    trial with resolution is the same floats as without; the same comparison does see the
    resolver where agents stall (the exact swap), so it can fail."""
    params = scaled_params(5)
    sc = sample_trials(1, 0, params, 5)[0]
    without = run_trial(policy, sc, params, max_steps=400)
    dr = DeadlockResolution(params.dt)
    assert _longest_stall(without, sc, params, dr) < dr._n_stall  # the premise
    with_dr = run_trial(policy, sc, params, max_steps=400, deadlock_resolution=True)
    np.testing.assert_array_equal(with_dr.p, without.p)
    assert with_dr.n_deadlock_active == 0
    swap_params = scaled_params(4)
    swap = named_scenario("swap", 4, jitter=0.0)
    stuck = run_trial(policy, swap, swap_params, max_steps=200)
    assert _longest_stall(stuck, swap, swap_params, dr) >= dr._n_stall  # agents do stall here
    freed = run_trial(policy, swap, swap_params, max_steps=200, deadlock_resolution=True)
    assert freed.n_deadlock_active > 0
    assert not np.array_equal(freed.p, stuck.p)


def test_antipodal_8_converges_under_pcca_with_deadlock_resolution():
    params = scaled_params(8)
    for sc in (named_scenario("antipodal", 8, jitter=0.0), named_scenario("antipodal", 8)):
        res = run_trial("pcca", sc, params, record=False, deadlock_resolution=True)
        assert res.converged, res.time_to_goal
        assert res.h_min >= -0.05


def test_exact_swap_deadlocks_without_and_converges_with_resolution():
    params = scaled_params(4)
    sc = named_scenario("swap", 4, jitter=0.0)
    stuck = run_trial("pcca", sc, params, record=False, max_steps=800)
    freed = run_trial("pcca", sc, params, record=False, deadlock_resolution=True)
    assert not stuck.converged and max(np.abs(stuck.path_length)) > 0
    assert freed.converged and freed.h_min >= -0.2


def test_deadlock_resolution_option_errors():
    with pytest.raises(ValueError, match="deadlock_resolution needs a safety filter"):
        make_policy("none", deadlock_resolution=True)
    with pytest.raises(ValueError, match="angle must be in"):
        make_policy("pcca", deadlock_resolution={"angle": 120})
    with pytest.raises(ValueError, match="must be True, False, .turns., .right_hand. or a dict"):
        make_policy("pcca", deadlock_resolution="yes")


def test_scene_table_adds_h_obs_min_only_with_obstacles(tmp_path):
    import csv
    from dataclasses import replace

    from cbf_marl.montecarlo.config import TableConfig
    from cbf_marl.montecarlo.tables import run_tables

    def header(path):
        with open(path, newline="") as f:
            return next(csv.reader(f))

    params = replace(scaled_params(4), horizon=5.0)
    for scene, has_obstacles in (("doorway", True), ("swap", False)):
        cfg = TableConfig(trials=2, policies=("pcca", "df"), n_agents=4, tables=(1,),
                          params=params, scene=scene,
                          policy_options={"pcca": {"deadlock_resolution": True}})
        out = tmp_path / scene
        run = run_tables(cfg, out, n_jobs=1, progress=False)
        assert ("h_obs_min" in header(out / "trials.csv")) == has_obstacles
        assert ("h_obs_min" in header(out / "table1.csv")) == has_obstacles
        assert "n_deadlock_active" in header(out / "trials.csv")
        assert "--scene " + scene in cfg.command()
        if has_obstacles:
            assert run.rows[1]["pcca"]["h_obs_min"] >= -0.05
        starts = [sc.starts for sc in scene_trials(scene, 2, 0, params, 4)]
        assert not np.allclose(starts[0], starts[1])  # per-trial perturbations
    with pytest.raises(ValueError, match="scene must be one of"):
        TableConfig(scene="nope")
    with pytest.raises(ValueError, match="n_agents for scene 'crossing' must be in 4..16"):
        TableConfig(scene="crossing", n_agents=2)


def test_scene_snapshot_and_gif(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from PIL import Image

    from cbf_marl.scene_figures import scene_gif, scene_snapshot

    fig = scene_snapshot("doorway", 2)
    ax = fig.axes[0]
    assert ax.get_title().startswith("PCCA, doorway (N = 2): t = ")
    assert sum(pt.get_fill() and pt.radius == 1.0 for pt in ax.patches) == 8  # the wall (R0 = 11)
    path = scene_gif("swap", 2, tmp_path / "s.gif", max_time=3.0, deadlock_resolution=True)
    with Image.open(path) as im:
        assert im.n_frames == 7  # 60 steps, every 10th and the last
    assert path.stat().st_size < 300_000


def test_fig1_snapshot_of_a_scene_run_draws_its_trial():
    import matplotlib

    matplotlib.use("Agg")
    from cbf_marl.plotting import fig1_snapshot

    ax = fig1_snapshot(scaled_params(2), 0, 2, scene="doorway").axes[0]
    assert "doorway trial 0" in ax.get_title()
    assert sum(pt.get_fill() and pt.radius == 1.0 for pt in ax.patches) == 8  # the door's wall


def test_a_scene_carries_its_arena():
    sc = named_scenario("antipodal", 8)
    assert sc.arena_radius == scaled_params(8).arena_radius
    res = run_trial("pcca", sc, record=False, max_steps=5)  # no hand-made params
    assert res.steps == 5
    # explicit params win: the paper's R0 = 11 is too small for this ring
    with pytest.raises(ValueError, match="not fully inside the arena"):
        run_trial("pcca", sc, scaled_params(5), record=False, max_steps=5)
    assert sample_trials(1, 0)[0].arena_radius is None  # the paper's trials: R0 = 11
    assert sample_trials(1, 0)[0].default_params().arena_radius == 11.0
    with pytest.raises(ValueError, match="arena_radius must be a finite number > 0"):
        type(sc)(sc.starts, sc.goals, arena_radius=-1.0)


def test_scenario_file_keeps_its_arena(tmp_path):
    from cbf_marl.montecarlo.report import load_scenario, save_scenario

    sc = named_scenario("doorway", 6, seed=2)
    back = load_scenario(save_scenario(tmp_path / "d.json", sc))
    assert back.arena_radius == sc.arena_radius
    np.testing.assert_array_equal(back.obstacles, sc.obstacles)


def test_animate_a_scene(tmp_path, capsys):
    from cbf_marl.cli import main

    gif = tmp_path / "door.gif"
    rc = main(["animate", "--scene", "doorway", "--n-agents", "4", "--trial", "1",
               "--policy-option", "deadlock_resolution=True", "--horizon", "1",
               "--stride", "10", "--out", str(gif)])
    assert rc == 0 and gif.is_file()
    assert "doorway trial 1" in capsys.readouterr().out
    assert main(["animate", "--scene-jitter", "0", "--out", str(gif)]) != 0
    assert "--scene-jitter needs --scene" in capsys.readouterr().err


def test_deadlock_resolution_empty_dict_is_on_and_reported(tmp_path):
    """Issue 20 item 12: ``deadlock_resolution={}`` turns resolution on (defaults), so trials.csv
    must carry n_deadlock_active, as with True (old code dropped it: ``{}`` is falsy)."""
    import csv
    from dataclasses import replace

    from cbf_marl.montecarlo.config import TableConfig
    from cbf_marl.montecarlo.tables import run_tables
    from cbf_marl.scene_figures import policy_label

    assert make_policy("pcca", deadlock_resolution={}).deadlock is not None
    params = replace(scaled_params(4), horizon=3.0)
    cfg = TableConfig(trials=1, policies=("pcca",), n_agents=4, tables=(1,), params=params,
                      scene="swap", policy_options={"pcca": {"deadlock_resolution": {}}})
    run_tables(cfg, tmp_path, n_jobs=1, progress=False)
    with open(tmp_path / "trials.csv", newline="") as f:
        assert "n_deadlock_active" in next(csv.reader(f))
    assert policy_label("pcca", {"deadlock_resolution": {}}) == "PCCA + deadlock res."
    assert policy_label("pcca", {"deadlock_resolution": False}) == "PCCA"


@pytest.mark.parametrize("angle,offset", [(30.0, 2.0), (-50.0, -3.0), (45.0, -2.5)])
def test_an_angled_off_centre_doorway(angle, offset):
    from cbf_marl.policies.bottleneck import bottlenecks

    sc = named_scenario("doorway", 8, seed=1, angle=angle, offset=offset, width=1.5)
    params = scaled_params(8)
    sc.validate(params)
    th = np.radians(angle)
    along = np.array([-np.sin(th), np.cos(th)])
    normal = np.array([np.cos(th), np.sin(th)])
    np.testing.assert_allclose(sc.obstacles[:, :2] @ normal, 0.0, atol=1e-12)  # on the line
    side = sc.starts @ normal
    assert (side < 0).sum() == 4 and (side > 0).sum() == 4  # 4 agents a side
    assert np.all(np.sign(sc.goals @ normal) == -np.sign(side))  # through the wall
    g = bottlenecks(sc.obstacles, params)
    assert len(g) == 1  # the door, found from the map
    np.testing.assert_allclose(g.m[0], offset * along, atol=1e-9)
    assert 2 * g.w[0] == pytest.approx(1.5 * 2 * params.agent_radius)
    with pytest.raises(ValueError, match="scene 'doorway' has no option 'angel'"):
        named_scenario("doorway", 8, angel=30)


@pytest.mark.parametrize("name", ["obstacles", "obstacles_dense"])
def test_blocked_obstacle_fields_block_every_straight_path(name):
    from cbf_marl.policies.path import segments_clear

    params = scaled_params(8)
    for seed in range(3):
        sc = named_scenario(name, 8, seed=seed, blocked=True)
        ob = sc.obstacles
        assert not segments_clear(sc.starts, sc.goals, ob[:, :2], ob[:, 2] + 2.0).any()
        sc.validate(params)
    assert len(named_scenario("obstacles_dense", 8).obstacles) == 8
    assert len(named_scenario("obstacles_dense", 16).obstacles) > 8  # the same density


def test_scene_options_reach_the_table():
    from cbf_marl.montecarlo.config import TableConfig

    prm = scaled_params(8)
    cfg = TableConfig(trials=2, scene="doorway", n_agents=8, params=prm,
                      scene_options={"angle": 30.0, "offset": 2.0})
    assert "--scene-option angle=30.0" in cfg.command()
    plain = TableConfig(trials=2, scene="doorway", n_agents=8, params=prm).trial_set()
    assert not np.allclose(cfg.trial_set()[0].obstacles[:3], plain[0].obstacles[:3])
    with pytest.raises(ValueError, match="scene_options need a scene"):
        TableConfig(scene_options={"angle": 3.0})
