"""jaxguide.MPC (its step) against the NumPy reference MPC (jaxguide.reference.mpc_numpy).

One jitted, vmapped MPC step per dtype (session scope, batch B, N = 40); every default-run batch has
the same shapes, so each compiles once.  The reference is solved in a loop: by Clarabel (through
qpsolvers) in the default run, where proxsuite's sparse solver takes ~8-15 s per instance on the shared
2-core machine, and by proxsuite (called directly, the brief's settings) on one default instance (also
checked against Clarabel) and on every 16th slow instance.  The float32 comparison is marked slow
(a second compilation).  Tolerances (float64): max_j |z_jax - z_ref| / max(1, |z_ref|_inf) <= 1e-6 for
z = (chi, lambda), |J_jax - J_ref| <= 1e-8 max(1, |J_ref|), constraint violation <= 1e-8; float32
<= 1e-2 (measured and printed).
"""

from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from jaxguide import mpc
from jaxguide.corridors import Polytope
from jaxguide.linearization import discretize
from jaxguide.params import TACTICAL, Params, validate
from jaxguide.reference import mpc_numpy as ref
from jaxguide.status import Status, describe, ok

B = 32  # batch of every jitted call
N_P = 16  # planes per polytope (padded)
MAX_ITER = 80
TOL64 = 1e-12  # mean complementarity <= 1e-12 (the setting; the solver reaches ~1e-14)
FAST = "clarabel"
P0 = TACTICAL
G0 = P0.guidance
N = G0.horizon
NU_S, N_T = G0.nu_s, G0.n_t
TRACES = {"f64": 0, "f32": 0, "grad": 0}

KEYS = ("chi0", "i", "waypoints", "waypoint_mask", "F", "f", "plane_mask", "r_O", "r_O_mask", "d_term", "psi_f",
        "prev", "params")


# ------------------------------------------------------------------------------------------------
# random instances


def random_params(rng) -> Params:
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    ev_r = rng.uniform(0.3, 3.0, 3)
    R_r = Q @ np.diag(ev_r) @ Q.T
    R_r = 0.5 * (R_r + R_r.T)
    ev_l = rng.uniform(1e-3, 1e-1, 4)
    R_l = np.diag(ev_l)
    R_rl = rng.uniform(-1, 1, (3, 4)) * 0.25 * math.sqrt(ev_r.min() * ev_l.min())
    mu15 = rng.uniform(0.3, 1.0)
    p = P0.replace(
        mu13=rng.uniform(0.3, 1.0), mu14=rng.uniform(0.2, 3.0), R_r=R_r, R_rl=R_rl, R_l=R_l,
        q_psi=rng.uniform(0.1, 2.0), q_r=rng.normal(scale=0.05, size=3), q_l=rng.normal(scale=0.01, size=4),
        R_rf=np.diag(rng.uniform(1.0, 30.0, 3)), nu_dis=rng.uniform(0.5, 0.98), mu15=mu15,
        mu16=mu15 + rng.uniform(0.2, 1.0), mu17=rng.uniform(0.0, 1.0), mu18=rng.uniform(0.0, 1.0),
        psi_max=rng.uniform(1.0, math.pi),
    )
    return validate(_as_float(p))


def _as_float(p: Params, dtype=np.float64) -> Params:
    """Every float leaf as an array of dtype (so that params stack and vmap)."""
    return jax.tree_util.tree_map(lambda a: np.asarray(a, dtype) if np.asarray(a).dtype.kind == "f" else np.asarray(a),
                                  p)


_INIT = jax.tree_util.tree_map(np.asarray, mpc.MPC().init(P0, n_planes=N_P))  # hover, no warm start


def prev_of(roll, pitch, thrust):
    """An MPCState with the given previous predictions (barrier weights) and no warm start."""
    return dataclasses.replace(_INIT, roll=np.asarray(roll), pitch=np.asarray(pitch), thrust=np.asarray(thrust))


def reference(inst):
    return mpc.MPCReference(inst["i"], inst["waypoints"], inst["waypoint_mask"], inst["r_O"], inst["r_O_mask"],
                            inst["d_term"], inst["psi_f"])


def polytope(inst):
    return Polytope(inst["F"], inst["f"], inst["plane_mask"], np.int32(0))


def step_args(inst):
    """The five arguments of MPC.step: (state, chi0, reference, polytope, params)."""
    return inst["prev"], inst["chi0"], reference(inst), polytope(inst), inst["params"]


def mpc_step(inst, **settings):
    """One step (cold: the instance's state has no warm start); returns the MPCOutput."""
    return mpc.MPC(**settings).step(*step_args(inst))[0]


def check(inst):
    mpc.check_inputs(inst["chi0"], reference(inst), polytope(inst), inst["params"])


def hover():
    v = P0.vehicle
    return prev_of(np.zeros(N + 1), np.zeros(N + 1), np.full((N + 1, 4), v.m * v.g / 4))


def box_planes(lo, hi):
    F = np.concatenate([np.eye(3), -np.eye(3)])
    return F, np.concatenate([hi, -lo])


def random_instance(rng, i=None, hold=None, params=None) -> dict:
    """A random feasible instance near hover: waypoints ~0.2 m apart, a polytope with planes close
    to the window (active), two masked planes that cut it, random weights, prev and horizon position."""
    i = int(rng.integers(0, N_T)) if i is None else i
    hold = bool(rng.random() < 0.2) if hold is None else hold
    p = random_params(rng) if params is None else params
    d0 = rng.normal(size=3) * np.array([1.0, 1.0, 0.3])
    d0 /= np.linalg.norm(d0)
    wp = [rng.uniform(-1, 1, 3)]
    for _ in range(NU_S + 1):
        d = d0 + 0.3 * rng.normal(size=3)
        wp.append(wp[-1] + 0.2 * d / np.linalg.norm(d))
    wp = np.array(wp)
    n_valid = int(rng.integers(2, NU_S + 2)) if hold else NU_S + 2
    mask = np.arange(NU_S + 2) < n_valid
    wp[~mask] = rng.normal(size=(int((~mask).sum()), 3)) * 5  # junk where masked
    seg = wp[1] - wp[0]
    r0 = wp[0] + (i / N_T) * seg + rng.normal(scale=0.03, size=3)
    chi0 = np.zeros(14)
    chi0[0:3] = r0
    chi0[3:6] = 0.4 * seg / np.linalg.norm(seg) * rng.uniform(0, 1) + rng.normal(scale=0.1, size=3)
    chi0[6:9] = rng.normal(scale=0.3, size=3)
    chi0[9:12] = rng.normal(scale=1.0, size=3)
    psi_f = rng.uniform(-math.pi, math.pi)
    chi0[12] = psi_f + rng.uniform(-0.5, 0.5) + 2 * math.pi * int(rng.integers(-1, 2))
    chi0[13] = rng.normal(scale=0.2)
    pts = np.concatenate([wp[mask], r0[None]])
    F0, f0 = box_planes(pts.min(0) - rng.uniform(0.1, 0.6, 3), pts.max(0) + rng.uniform(0.1, 0.6, 3))
    Fr = rng.normal(size=(6, 3))
    Fr /= np.linalg.norm(Fr, axis=1, keepdims=True)
    fr = np.max(pts @ Fr.T, axis=0) + rng.uniform(0.02, 0.3, 6)
    # three of them run along the chord from the start to the terminal waypoint, just outside it, so
    # that waypoints and the start's velocity push the solution against them
    ends = np.stack([r0, wp[min(NU_S, n_valid - 1)]])
    chord = (ends[1] - ends[0]) / max(np.linalg.norm(ends[1] - ends[0]), 1e-9)
    Fc = Fr[3:] - np.outer(Fr[3:] @ chord, chord)
    Fr[3:] = Fc / np.linalg.norm(Fc, axis=1, keepdims=True)
    fr[3:] = (np.max(ends @ Fr[3:].T, axis=0) + float(G0.dT) * np.maximum(Fr[3:] @ chi0[3:6], 0.0)
              + rng.uniform(0.005, 0.05, 3))
    Fm = rng.normal(size=(2, 3))  # masked planes through the window's middle: would cut it
    Fm /= np.linalg.norm(Fm, axis=1, keepdims=True)
    fm = Fm @ pts.mean(0)
    F = np.concatenate([F0, Fr, Fm, np.zeros((N_P - 14, 3))])
    f = np.concatenate([f0, fr, fm, np.zeros(N_P - 14)])
    pmask = np.concatenate([np.ones(12, bool), np.zeros(N_P - 12, bool)])
    dirs = rng.normal(size=(NU_S, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    r_O = wp[:NU_S] + dirs * rng.uniform(0.4, 3.0, (NU_S, 1))
    r_O_mask = rng.random(NU_S) < 0.8
    v = P0.vehicle
    if rng.random() < 0.3:
        prev = hover()
    else:
        prev = prev_of(rng.uniform(-0.2, 0.2, N + 1), rng.uniform(-0.2, 0.2, N + 1),
                       v.m * v.g / 4 + rng.uniform(-1, 1, (N + 1, 4)))
    return dict(chi0=chi0, i=np.int32(i), waypoints=wp, waypoint_mask=mask, F=F, f=f, plane_mask=pmask, r_O=r_O,
                r_O_mask=r_O_mask, d_term=np.float64(rng.uniform(0.2, 2.5)), psi_f=np.float64(psi_f), prev=prev,
                params=p)


def translated(inst, T):
    out = dict(inst)
    out["chi0"] = inst["chi0"].copy()
    out["chi0"][0:3] += T
    out["waypoints"] = inst["waypoints"] + T
    out["r_O"] = inst["r_O"] + T
    out["f"] = inst["f"] + inst["F"] @ T
    return out


#: stiff tracking weights for the 2 m step: without the tilt rows the pitch reaches ~0.8 rad > 0.6 rad
P_TILT = P0.replace(R_r=20.0 * np.eye(3), R_l=1e-4 * np.eye(4))


def tilt_instance(params=None):
    """Hover at the origin, the window jumps 2 m along x (a demanding step with P_TILT)."""
    wp = np.array([[2.0 + 0.2 * k, 0.0, 1.0] for k in range(NU_S + 2)])
    chi0 = np.zeros(14)
    chi0[2] = 1.0
    F, f = box_planes(np.array([-3.0, -3.0, -2.0]), np.array([6.0, 3.0, 4.0]))
    return dict(chi0=chi0, i=np.int32(0), waypoints=wp, waypoint_mask=np.ones(NU_S + 2, bool),
                F=np.concatenate([F, np.zeros((N_P - 6, 3))]), f=np.concatenate([f, np.zeros(N_P - 6)]),
                plane_mask=np.arange(N_P) < 6, r_O=wp[:NU_S] + np.array([0.0, 1.5, 0.0]),
                r_O_mask=np.ones(NU_S, bool), d_term=np.float64(2.0), psi_f=np.float64(0.0), prev=hover(),
                params=_as_float(P_TILT if params is None else params))


def grad_instance():
    """Waypoints along +x, drifting toward the plane y <= 0.05 (active), r_O 2 m off (f_sat = 0.5)."""
    wp = np.array([[0.2 * k, 0.0, 1.0] for k in range(NU_S + 2)])
    chi0 = np.zeros(14)
    chi0[0:3] = [0.02, 0.0, 1.0]
    chi0[3:6] = [0.4, 0.35, 0.0]
    F, f = box_planes(np.array([-1.0, -1.0, 0.0]), np.array([2.0, 0.05, 2.0]))
    p = _as_float(P0.replace(mu13=0.6, mu14=1.0, R_r=np.diag([1.0, 2.0, 0.5])))
    return dict(chi0=chi0, i=np.int32(2), waypoints=wp, waypoint_mask=np.ones(NU_S + 2, bool),
                F=np.concatenate([F, np.zeros((N_P - 6, 3))]), f=np.concatenate([f, np.zeros(N_P - 6)]),
                plane_mask=np.arange(N_P) < 6, r_O=wp[:NU_S] + np.array([0.0, 2.0, 0.0]),
                r_O_mask=np.ones(NU_S, bool), d_term=np.float64(1.2), psi_f=np.float64(0.0), prev=hover(), params=p)


def cast(inst, dtype):
    def c(a):
        a = np.asarray(a)
        return a.astype(dtype) if a.dtype.kind == "f" else a

    return jax.tree_util.tree_map(c, inst)


# ------------------------------------------------------------------------------------------------
# the jitted, vmapped steps (session scope) and batching helpers


def _step(inst, *, tol, counter):
    TRACES[counter] += 1  # a Python side effect: runs once per trace
    return mpc_step(inst, max_iter=MAX_ITER, tol=tol)


@pytest.fixture(scope="session")
def step64():
    return jax.jit(jax.vmap(functools.partial(_step, tol=TOL64, counter="f64")))


@pytest.fixture(scope="session")
def step32():
    return jax.jit(jax.vmap(functools.partial(_step, tol=None, counter="f32")))


def run_batch(fn, insts):
    """Run instances through a batched step in chunks of B (padded by repetition); list of outputs."""
    outs = []
    for k in range(0, len(insts), B):
        chunk = insts[k:k + B]
        chunk = chunk + [chunk[-1]] * (B - len(chunk))
        stacked = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *chunk)
        res = jax.device_get(fn(stacked))
        for j in range(min(B, len(insts) - k)):
            outs.append(jax.tree_util.tree_map(lambda a, j=j: np.asarray(a)[j], res))
    return outs


def solve_ref(inst, solver="proxsuite", escalations=2):
    return ref.mpc_step_numpy(*(inst[k] for k in KEYS), solver=solver, escalations=escalations)


def compare(out, r):
    """(z error, objective error, violation of the JAX solution in the reference QP)."""
    z_jax = np.concatenate([out.qp.x.ravel(), out.qp.u.ravel()])
    z_ref = np.concatenate([r["x"].ravel(), r["u"].ravel()])
    ez = np.max(np.abs(z_jax - z_ref)) / max(1.0, np.max(np.abs(z_ref)))
    eJ = abs(float(out.objective) - r["objective"]) / max(1.0, abs(r["objective"]))
    viol = ref.qp_violation(r, ref.pack_z(r, out.qp.x, out.qp.u, out.qp.t, out.qp.tT))
    return ez, eJ, viol


def _finite(out):
    return all(np.all(np.isfinite(a)) for a in jax.tree_util.tree_leaves(out) if np.asarray(a).dtype.kind == "f")


# ------------------------------------------------------------------------------------------------
# the default instance set: one batch of random instances, one batch of special instances

N_DEFAULT = 30
T_SHIFT = np.array([3.7, -2.1, 5.3])


@pytest.fixture(scope="session")
def default_set():
    rng = np.random.default_rng(20260)
    rand = [random_instance(rng, i=k % N_T) for k in range(N_DEFAULT)]
    base = random_instance(np.random.default_rng(7), i=4, hold=False)
    # infeasible: the start outside one of its planes by more than dT |v0|
    infeas = dict(base)
    q = 6  # a random-normal plane
    margin = 0.1 + float(G0.dT) * np.linalg.norm(base["chi0"][3:6])
    infeas["f"] = base["f"].copy()
    infeas["f"][q] = base["F"][q] @ base["chi0"][0:3] - margin
    # unreachable terminal waypoint: 30 m away
    far = dict(base)
    far["waypoints"] = base["waypoints"].copy()
    far["waypoints"][NU_S:] += np.array([30.0, 0.0, 0.0])
    far["F"], far["f"] = base["F"].copy(), base["f"].copy()
    far["F"][:6], far["f"][:6] = box_planes(np.full(3, -50.0), np.full(3, 50.0))
    far["plane_mask"] = np.arange(N_P) < 6
    # terminal waypoint outside the polytope (a plane between the start and r_hat_{k+nu_s})
    cut = dict(base)
    w = base["waypoints"]
    n = (w[NU_S] - w[0]) / np.linalg.norm(w[NU_S] - w[0])
    cut["F"], cut["f"] = base["F"].copy(), base["f"].copy()
    cut["F"][6], cut["f"][6] = n, n @ (0.5 * (w[1] + w[2]))
    cut["plane_mask"] = base["plane_mask"].copy()
    # masked r_O holding NaN (check_inputs allows it) vs the same instance with finite junk there
    nan_rO = dict(base)
    nan_rO["r_O_mask"] = np.array([True, False, True, False])
    nan_rO["r_O"] = base["r_O"].copy()
    nan_rO["r_O"][~nan_rO["r_O_mask"]] = np.nan
    junk_rO = dict(nan_rO)
    junk_rO["r_O"] = base["r_O"].copy()
    special = {"base": base, "translated": translated(base, T_SHIFT), "infeasible": infeas, "far": far, "cut": cut,
               "tilt": tilt_instance(), "nan_rO": nan_rO, "junk_rO": junk_rO,
               "hold_translated": translated(random_instance(np.random.default_rng(8), i=7, hold=True), T_SHIFT),
               "hold": random_instance(np.random.default_rng(8), i=7, hold=True)}
    return rand, special


@pytest.fixture(scope="session")
def default_results(step64, default_set):
    rand, special = default_set
    out_rand = run_batch(step64, rand)
    names = list(special)
    out_sp = dict(zip(names, run_batch(step64, [special[k] for k in names]), strict=True))
    return out_rand, out_sp


# ------------------------------------------------------------------------------------------------
# tests


def test_zoh_matches_linearization():
    A, Bm = ref.zoh_np(P0)
    Aj, Bj = (np.asarray(x) for x in discretize(G0))
    assert np.max(np.abs(A - Aj)) <= 1e-12 and np.max(np.abs(Bm - Bj)) <= 1e-14


def test_reference_solvers_agree(default_set, default_results):
    """proxsuite (direct, the brief's settings) = Clarabel = the JAX step on one instance."""
    inst = default_set[1]["tilt"]  # 6 planes, active tilt rows: proxsuite's fastest default instance
    a, b = solve_ref(inst, "proxsuite"), solve_ref(inst, "clarabel")
    ez, eJ, viol = compare(default_results[1]["tilt"], a)
    print(f"\nJAX vs proxsuite: z err {ez:.2e}, J err {eJ:.2e}, violation {viol:.2e}")
    assert ez <= 1e-6 and eJ <= 1e-8 and viol <= 1e-8
    za, zb = np.concatenate([a["x"].ravel(), a["u"].ravel()]), np.concatenate([b["x"].ravel(), b["u"].ravel()])
    assert np.max(np.abs(za - zb)) / max(1, np.max(np.abs(za))) <= 1e-7
    assert abs(a["objective"] - b["objective"]) <= 1e-8 * max(1, abs(a["objective"]))
    for r in (a, b):  # the assembled QP's objective (+ constant) equals the direct evaluation
        assert abs(r["objective"] - r["objective_qp"]) <= 1e-9 * max(1, abs(r["objective"]))
        assert r["violation"] <= 1e-8
    with pytest.raises(ValueError, match="solver"):
        solve_ref(inst, "gurobi")


PROBLEM_BITS = int(Status.PRIMAL_INFEASIBLE | Status.TERMINAL_SOFTENED | Status.START_OUTSIDE_POLYTOPE
                   | Status.FACTOR_CLIPPED)


def _check_against_reference(outs, insts, solvers):
    errs = []
    active = 0
    not_ok = 0
    for out, inst, solver in zip(outs, insts, solvers, strict=True):
        r = solve_ref(inst, solver)
        ez, eJ, viol = compare(out, r)
        errs.append((ez, eJ, viol))
        if not ok(int(out.status)):
            print(f"\n  not ok ({describe(int(out.status))}): z err {ez:.2e}, J err {eJ:.2e}")
        # an active plane: a polytope row tight (within 1e-7) at some stage of the reference solution
        x = r["x"][int(inst["i"]) + 1:, 0:3] + r["r_ref"]
        pm = inst["plane_mask"]
        active += bool(np.any(x @ inst["F"][pm].T - inst["f"][pm] > -1e-7))
        assert (int(out.status) & PROBLEM_BITS) == (r["status"] & PROBLEM_BITS), (int(out.status), r["status"])
        not_ok += not ok(int(out.status))
    e = np.array(errs)
    print(f"\nfloat64 vs reference ({len(insts)} instances, {active} with an active plane, {not_ok} not "
          f"ok): max z err {e[:, 0].max():.2e}, max J err {e[:, 1].max():.2e}, "
          f"max violation {e[:, 2].max():.2e}")
    assert e[:, 0].max() <= 1e-6
    assert e[:, 1].max() <= 1e-8
    assert e[:, 2].max() <= 1e-8
    return active


def test_random_instances_float64(default_set, default_results):
    rand, _ = default_set
    outs, _ = default_results
    active = _check_against_reference(outs, rand, [FAST] * len(rand))
    assert active >= len(rand) // 3  # the polytopes really constrain the solutions
    assert all(_finite(o) for o in outs)


def test_escalation_restarts_the_rows(step64):
    """A feasible instance whose hard-row multiplier (2.9e6) needs the penalty raised twice (w = 1e4 -> 1e8):
    the second raised solve, warm-started from the first one's slacks and duals, stalled at max_iter and the
    step reported SOLVED|PRIMAL_INFEASIBLE with a 0.8 error (instance 22 of the slow float64 set)."""
    rng = np.random.default_rng(777)
    inst = [random_instance(rng, i=k % N_T) for k in range(23)][22]
    out = run_batch(step64, [inst])[0]
    r = solve_ref(inst, FAST)
    assert r["status"] & Status.PENALTY_SATURATED, describe(r["status"])
    st = int(out.status)
    assert ok(st) and st & Status.PENALTY_SATURATED, describe(st)
    ez, eJ, viol = compare(out, r)
    assert ez <= 1e-6 and eJ <= 1e-8 and viol <= 1e-8, (ez, eJ, viol)


@pytest.mark.slow
def test_random_instances_float64_many(step64):
    rng = np.random.default_rng(777)
    insts = [random_instance(rng, i=k % N_T) for k in range(224)]
    outs = run_batch(step64, insts)
    # Clarabel is the truth here (as in the QP fuzz tests); proxsuite agrees with it to ~1e-11 where both run
    # (test_reference_solvers_agree), but its sparse solver at eps 1e-10 took over 6 CPU minutes on the first
    # instance of this set, so proxsuite on every 16th instance kept this test from finishing in 77 minutes
    _check_against_reference(outs, insts, [FAST] * len(insts))


@pytest.mark.slow  # its own compilation (~40-90 s on the shared 2-core machine)
def test_float32(step32, default_set):
    rand, _ = default_set
    rng = np.random.default_rng(777)  # and the first 64 instances of the slow float64 set
    rand = rand + [random_instance(rng, i=k % N_T) for k in range(64)]
    r32 = run_batch(step32, [cast(x, np.float32) for x in rand])
    # float32 does not escalate the elastic penalty (qp.solve): where the float64 reference does
    # (PENALTY_SATURATED), float32 answers the posed problem, so it is compared with the reference's
    # posed-w solution (escalations=0); its hard slacks are then within infeas_tol + 10 tol (ok) or flagged.
    errs, n_saturated, n_saturated_ok = [], 0, 0
    for out, inst in zip(r32, rand, strict=True):
        r = solve_ref(inst, FAST)
        if r["status"] & Status.PENALTY_SATURATED:
            n_saturated += 1
            n_saturated_ok += ok(int(out.status))
            r = solve_ref(inst, FAST, escalations=0)
        z_jax = np.concatenate([out.qp.x.ravel(), out.qp.u.ravel()]).astype(float)
        z_ref = np.concatenate([r["x"].ravel(), r["u"].ravel()])
        errs.append(np.max(np.abs(z_jax - z_ref)) / max(1.0, np.max(np.abs(z_ref))))
    n_ok = sum(ok(int(o.status)) for o in r32)
    print(f"\nfloat32 vs float64 reference: max z err {np.max(errs):.2e}, median {np.median(errs):.2e}, "
          f"{n_ok}/{len(r32)} ok; {n_saturated} penalty-saturated in float64, {n_saturated_ok} of them ok in float32")
    assert all(_finite(o) for o in r32)
    assert np.max(errs) <= 1e-2
    assert n_ok >= len(r32) - n_saturated - 1  # every member the reference solves without escalation, but one


def test_special_statuses(default_results, default_set):
    _, sp = default_results
    _, insts = default_set
    o = sp["infeasible"]
    assert _finite(o)
    assert int(o.status) & Status.PRIMAL_INFEASIBLE and int(o.status) & Status.START_OUTSIDE_POLYTOPE
    r = solve_ref(insts["infeasible"], FAST)
    assert r["status"] & Status.PRIMAL_INFEASIBLE and r["status"] & Status.START_OUTSIDE_POLYTOPE
    for name in ("far", "cut"):
        o = sp[name]
        assert _finite(o), name
        assert int(o.status) & Status.TERMINAL_SOFTENED, name
        r = solve_ref(insts[name], FAST)
        assert r["status"] & Status.TERMINAL_SOFTENED, name
    o = sp["cut"]
    assert ok(int(o.status))  # TERMINAL_SOFTENED is advisory
    ez, eJ, viol = compare(o, solve_ref(insts["cut"], FAST))
    assert ez <= 1e-6 and eJ <= 1e-8 and viol <= 1e-8, (ez, eJ, viol)
    assert not int(sp["base"].status) & Status.TERMINAL_SOFTENED


def test_far_terminal_solved_accurately(default_results, default_set):
    """A terminal waypoint 30 m out of reach: softened, yet solved to the tolerance (this broke down in
    the Riccati recursion before the Joseph form, and then stalled in the dual residual before the
    D cap of 1e8 with one refinement step)."""
    o = default_results[1]["far"]
    ez, eJ, viol = compare(o, solve_ref(default_set[1]["far"], FAST))
    print(f"\nfar terminal: status {int(o.status)}, iterations {int(o.iterations)}, z err {ez:.2e}, J err {eJ:.2e}")
    assert ok(int(o.status))
    assert ez <= 1e-6 and eJ <= 1e-8 and viol <= 1e-8


def test_masked_r_O_may_hold_nan(default_results):
    """check_inputs accepts NaN in a masked r_O; the step must ignore it (as with finite junk there)."""
    _, sp = default_results
    a, b = sp["nan_rO"], sp["junk_rO"]
    assert not int(b.status) & Status.NONFINITE_INPUT
    assert not int(a.status) & Status.NONFINITE_INPUT, "a NaN in a masked r_O reached the QP"
    assert np.max(np.abs(a.lam - b.lam)) <= 1e-12


def test_translation_invariance(default_results):
    _, sp = default_results
    for a, b in (("base", "translated"), ("hold", "hold_translated")):
        oa, ob = sp[a], sp[b]
        scale = max(1.0, np.max(np.abs(oa.lam)))
        assert np.max(np.abs(oa.lam - ob.lam)) <= 1e-8 * scale
        ca, cb = oa.chi_pred.copy(), ob.chi_pred.copy()
        cb[:, 0:3] -= T_SHIFT
        assert np.max(np.abs(ca - cb)) <= 1e-8 * max(1.0, np.max(np.abs(ca)))
        assert np.max(np.abs(ob.r_ref - oa.r_ref - T_SHIFT)) <= 1e-12


def test_no_recompile(step64, default_results, default_set):
    # default_results made two calls (random and special batches) with new values of the same shapes
    assert TRACES["f64"] == 1
    assert step64._cache_size() == 1
    rand, _ = default_set
    moved = [translated(x, np.array([0.1, 0.2, 0.3])) for x in rand[:B]]
    run_batch(step64, moved)
    assert TRACES["f64"] == 1 and step64._cache_size() == 1


def test_tilt_limits_on_a_two_metre_step(default_results, default_set):
    _, sp = default_results
    _, insts = default_set
    o = sp["tilt"]
    beta = min(P0.vehicle.phi_max, P0.vehicle.theta_max)
    j = np.flatnonzero(o.valid)[1:]  # predicted stages (stage 0 is the measured hover)
    mr, mp = np.max(np.abs(o.roll[j])), np.max(np.abs(o.pitch[j]))
    r = solve_ref(insts["tilt"], FAST)
    rr, rp = np.max(np.abs(r["roll"][1:])), np.max(np.abs(r["pitch"][1:]))
    print(f"\n2 m step, tilt rows on: max |roll| {mr:.4f}, |pitch| {mp:.4f} rad (limit {beta}); "
          f"reference {rr:.4f}, {rp:.4f}")
    assert mr <= beta + 1e-6 and mp <= beta + 1e-6
    assert rr <= beta + 1e-6 and rp <= beta + 1e-6
    assert max(mp, mr) >= 0.5 * beta  # demanding: the step uses the tilt budget
    # JAX's predicted attitude (state_of_chi) agrees with the reference's flat-output formula
    assert np.max(np.abs(o.pitch[j] - r["pitch"][j])) <= 1e-6


def test_chapter_weighting_alone_measured():
    """attitude_constraints=False: what the barrier weighting alone does on the 2 m step (printed only)."""
    v = P0.vehicle
    for bw in (True, False):
        p = P_TILT.replace(attitude_constraints=False, barrier_weighting=bw)
        inst = tilt_instance(p)
        maxima = []
        for _ in range(3):  # iterate the weights on the previous prediction (total thrust split evenly)
            r = solve_ref(inst, FAST)
            acc = r["chi_pred"][:, 6:9] + np.array([0, 0, v.g])
            T = np.repeat((v.m * np.linalg.norm(acc, axis=1) / 4)[:, None], 4, 1)
            inst = dict(inst, prev=prev_of(r["roll"], r["pitch"], T))
            maxima.append(max(np.max(np.abs(r["roll"])), np.max(np.abs(r["pitch"]))))
        print(f"\nweighting only (barrier_weighting={bw}): max |roll|,|pitch| per iteration {np.round(maxima, 4)} rad "
              f"(limit {min(v.phi_max, v.theta_max)})")
        assert np.all(np.isfinite(maxima))


# ------------------------------------------------------------------------------------------------
# gradients (implicit adjoint) vs central finite differences of the reference


def _loss(theta, inst, c):
    TRACES["grad"] += 1
    p = inst["params"].replace(mu13=theta["mu13"], mu14=theta["mu14"], R_r=theta["R_r"])
    args = dict(inst, params=p, waypoints=theta["waypoints"], f=theta["f"])
    out = mpc_step(args, max_iter=MAX_ITER, tol=TOL64)
    return jnp.sum(out.lam0 * c), out


@pytest.fixture(scope="session")
def grad_fn():
    return jax.jit(jax.value_and_grad(_loss, has_aux=True))


def _theta(inst):
    g = inst["params"].guidance
    return {"mu13": np.float64(g.mu13), "mu14": np.float64(g.mu14), "R_r": np.asarray(g.R_r, float),
            "waypoints": inst["waypoints"].copy(), "f": inst["f"].copy()}


def _ref_loss(theta, inst, c, solver):
    p = inst["params"].replace(mu13=theta["mu13"], mu14=theta["mu14"], R_r=theta["R_r"])
    r = solve_ref(dict(inst, params=p, waypoints=theta["waypoints"], f=theta["f"]), solver)
    tight = np.concatenate([r["t"] > 1e-7, (r["qp"]["h"] - r["qp"]["G"] @ r["z"])[: len(r["t"])] < 1e-7])
    return float(np.sum(r["lam"][0] * c)), tight


def _check_grads(grad_fn, inst, solver, wp_index=2, plane=None):
    c = np.array([0.3, -0.7, 0.5, 0.2])
    theta = _theta(inst)
    (val, out), g = grad_fn(theta, inst, c)
    g = jax.device_get(g)
    # converged is what the gradient needs: the grad instance's elastic slack is active (SOLVED |
    # PRIMAL_INFEASIBLE, slack 0.016 in the reference too), so not ok, and its gradient is the relaxation's
    assert int(out.status) & Status.SOLVED and not int(out.status) & Status.MAX_ITERATIONS
    if plane is None:  # the most used polytope row at the reference solution
        r = solve_ref(inst, solver)
        x = r["x"][int(inst["i"]) + 1:, 0:3] + r["r_ref"]
        gap = inst["f"] - x @ inst["F"].T
        gap[:, ~inst["plane_mask"]] = np.inf
        plane = int(np.argmax(np.sum(np.abs(gap) < 1e-7, axis=0)))
        assert np.sum(np.abs(gap[:, plane]) < 1e-7) > 0, "no active plane"
    comps = [("mu13", ()), ("mu14", ()), ("R_r", (0, 0)), ("R_r", (1, 1)), ("R_r", (2, 2)),
             ("waypoints", (wp_index, 0)), ("waypoints", (wp_index, 1)), ("waypoints", (wp_index, 2)),
             ("f", (plane,))]
    report, skipped = [], 0
    for name, ix in comps:
        p0 = float(np.asarray(theta[name])[ix])
        h = 1e-5 * max(1.0, abs(p0))
        vals, sets = [], []
        for sgn in (1, -1):
            th = {k: np.array(v, copy=True) for k, v in theta.items()}
            if ix == ():
                th[name] = np.float64(p0 + sgn * h)
            else:
                th[name][ix] = p0 + sgn * h
            lv, tight = _ref_loss(th, inst, c, solver)
            vals.append(lv)
            sets.append(tight)
        if not np.array_equal(sets[0], sets[1]):  # an active-set change between p - h and p + h
            skipped += 1
            continue
        g_fd = (vals[0] - vals[1]) / (2 * h)
        g_j = float(np.asarray(g[name])[ix])
        report.append((name, ix, g_j, g_fd, abs(g_j - g_fd)))
        assert abs(g_j - g_fd) <= 1e-4 * abs(g_fd) + 1e-6, (name, ix, g_j, g_fd)
    print("\ngradients (JAX implicit vs central FD of the reference):")
    for name, ix, g_j, g_fd, e in report:
        print(f"  d/d{name}{list(ix)}: {g_j:+.6e} vs {g_fd:+.6e}  |diff| {e:.1e}")
    assert skipped <= 2 and len(report) >= len(comps) - 2
    return out


def test_gradients_vs_reference_fd(grad_fn):
    inst = grad_instance()
    g = inst["params"].guidance
    assert g.mu13 < 1 and np.linalg.norm(g.mu14 * (inst["waypoints"][0] - inst["r_O"][0])) > 1  # f_sat not flat
    _check_grads(grad_fn, inst, FAST)  # the active plane found is y <= 0.05


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_gradients_vs_reference_fd_more(grad_fn, seed):
    rng = np.random.default_rng(seed)
    inst = grad_instance()
    p = inst["params"].replace(mu13=rng.uniform(0.3, 0.9), mu14=rng.uniform(0.8, 2.0),
                               R_r=np.diag(rng.uniform(0.5, 3.0, 3)))
    inst = dict(inst, params=_as_float(p), i=np.int32(rng.integers(0, 3)))  # early i: the plane stays active
    _check_grads(grad_fn, inst, FAST, wp_index=int(rng.integers(1, NU_S + 1)))


def test_vmap_equals_loop(grad_fn, default_set, default_results):
    """The batched step (vmap over a while_loop) equals unbatched calls (the gradient fixture's forward)."""
    rand, _ = default_set
    outs, _ = default_results
    c = np.zeros(4)
    for k in (0, 5, 11):
        (_, single), _ = grad_fn(_theta(rand[k]), rand[k], c)
        single = jax.device_get(single)
        assert np.max(np.abs(single.lam - outs[k].lam)) <= 1e-10 * max(1.0, np.max(np.abs(outs[k].lam)))
        assert np.max(np.abs(single.chi_pred - outs[k].chi_pred)) <= 1e-10 * max(1.0, np.max(np.abs(outs[k].chi_pred)))
        assert int(single.status) == int(outs[k].status)


# ------------------------------------------------------------------------------------------------
# check_inputs


def test_check_inputs_raises():
    inst = random_instance(np.random.default_rng(5), i=3)
    def call(**kw):
        check(dict(inst, **kw))

    call()  # valid
    with pytest.raises(mpc.MPCInputError, match="chi0"):
        call(chi0=np.zeros(13))
    bad = inst["chi0"].copy()
    bad[4] = np.nan
    with pytest.raises(mpc.MPCInputError, match="chi0"):
        call(chi0=bad)
    with pytest.raises(mpc.MPCInputError, match="i = "):
        call(i=N_T)
    with pytest.raises(mpc.MPCInputError, match="i = "):
        call(i=-1)
    with pytest.raises(mpc.MPCInputError, match="waypoint_mask"):
        call(waypoint_mask=np.array([True, False, True, True, True, True]))
    with pytest.raises(mpc.MPCInputError, match="waypoint_mask"):
        call(waypoint_mask=np.zeros(NU_S + 2, bool))
    with pytest.raises(mpc.MPCInputError, match="waypoints"):
        call(waypoints=np.zeros((NU_S + 1, 3)))
    with pytest.raises(mpc.MPCInputError, match="F"):
        call(F=np.zeros((N_P, 2)))
    with pytest.raises(mpc.MPCInputError, match="plane_mask"):
        call(plane_mask=np.ones(N_P - 1, bool))
    rO = inst["r_O"].copy()
    rO[0] = np.inf
    with pytest.raises(mpc.MPCInputError, match="r_O"):
        call(r_O=rO, r_O_mask=np.ones(NU_S, bool))


# ------------------------------------------------------------------------------------------------
# input checks of mpc_step itself (issue 14, item 6): MPCInputError on concrete inputs, INVALID_INPUT
# and a hover command inside jit


def _bad_variants(base):
    """(name, instance) pairs, each invalid in one input, built from a valid non-hold instance."""
    v = base["params"].vehicle
    out = []
    for i in (-1, N_T, N_T + 7):
        out.append((f"i={i}", dict(base, i=np.int32(i))))
    out.append(("mask empty", dict(base, waypoint_mask=np.zeros(NU_S + 2, bool))))
    out.append(("mask not a prefix", dict(base, waypoint_mask=np.array([True, True, False, True, True, True]))))
    wp = base["waypoints"].copy()
    wp[3] = wp[2]
    out.append(("equal waypoints", dict(base, waypoints=wp)))
    for name, az in (("free fall", -float(v.g)), ("below free fall", -float(v.g) - 3.0)):
        c = base["chi0"].copy()
        c[8] = az
        out.append((name, dict(base, chi0=c)))
    for name, kw in (("dT=0", dict(dT=np.float64(0.0))), ("dT<0", dict(dT=np.float64(-0.05))),
                     ("dT subnormal", dict(dT=np.float64(5e-324))),  # zero to XLA (flush to zero)
                     ("m=0", dict(m=np.float64(0.0))), ("m<0", dict(m=np.float64(-1.3)))):
        out.append((name, dict(base, params=base["params"].replace(**kw))))
    return out


def _valid_edge_cases(base, hold):
    """Valid instances next to the invalid ones: repeated waypoints beyond the prefix (as the rollout pads a
    window), a one-waypoint window (a one-waypoint path), r''_z just above -g, i = n_t - 1."""
    nv = int(hold["waypoint_mask"].sum())
    wp = hold["waypoints"].copy()
    wp[nv:] = wp[nv - 1]
    one = dict(hold, waypoint_mask=np.arange(NU_S + 2) < 1, waypoints=np.repeat(hold["waypoints"][:1], NU_S + 2, 0))
    c = base["chi0"].copy()
    c[8] = -float(base["params"].vehicle.g) + 0.5
    return [("padded hold window", dict(hold, waypoints=wp)), ("one waypoint", one),
            ("r''_z = 0.5 - g", dict(base, chi0=c)), ("i = n_t - 1", dict(base, i=np.int32(N_T - 1)))]


def test_mpc_step_raises_on_concrete_bad_inputs(default_set):
    """Concrete (NumPy) inputs: mpc_step raises MPCInputError naming the argument, before any solve (the old
    step never called check_inputs and solved them, SOLVED)."""
    base = default_set[1]["base"]
    expect = {"i=": "i = ", "mask": "waypoint_mask", "equal": "waypoints 2 and 3", "fall": r"chi0\[8\]", "dT": "dT",
              "m=": "vehicle.m", "m<": "vehicle.m"}
    variants = _bad_variants(base)
    assert len(variants) == 13
    for name, inst in variants:
        frag = next(v for k, v in expect.items() if k in name)
        with pytest.raises(mpc.MPCInputError, match=frag):
            mpc_step(inst)
    # the same checks accept the valid edge cases (check_inputs only: no eager solve)
    for _, inst in _valid_edge_cases(base, default_set[1]["hold"]):
        check(inst)


def test_invalid_inputs_inside_jit_give_hover(step64, default_set, default_results):
    """Traced inputs (the session's jitted, vmapped step, no new compile): each invalid member gets
    INVALID_INPUT, not ok, and the hover command (lam = 0, r_ref = chi0[0:3], psi_ref = chi0[12]) with no
    NaN anywhere (free fall gave NaN roll, pitch and thrust, SOLVED); valid members in the same batch,
    the edge cases among them, are unaffected."""
    _, sp = default_set
    base = sp["base"]
    bad = _bad_variants(base)
    good = _valid_edge_cases(base, sp["hold"]) + [("base", base)]
    outs = run_batch(step64, [x for _, x in bad + good])
    assert TRACES["f64"] == 1 and step64._cache_size() == 1  # the batch reused the session's compile
    for (name, inst), o in zip(bad, outs[: len(bad)], strict=True):
        st = int(o.status)
        assert st & Status.INVALID_INPUT and not ok(st), (name, describe(st))
        assert _finite(o), name
        assert np.all(o.lam == 0) and np.all(o.lam0 == 0), name
        np.testing.assert_array_equal(o.r_ref, inst["chi0"][0:3], err_msg=name)
        assert float(o.psi_ref) == float(inst["chi0"][12]), name
        np.testing.assert_array_equal(o.chi_pred[:, 0:3], np.broadcast_to(inst["chi0"][0:3], (N + 1, 3)))
        assert np.all(o.roll == 0) and np.all(o.pitch == 0), name
    for (name, _), o in zip(good, outs[len(bad):], strict=True):
        st = int(o.status)
        assert not st & Status.INVALID_INPUT and st & Status.SOLVED and _finite(o), (name, describe(st))
    # a bad member leaves the others bit-identical; the padding beyond the prefix is ignored
    for o, ref_o in ((outs[-1], default_results[1]["base"]), (outs[len(bad)], default_results[1]["hold"])):
        np.testing.assert_array_equal(o.lam, ref_o.lam)
        assert int(o.status) == int(ref_o.status)
    assert ok(int(outs[-1].status))


def test_mpc_step_traces_over_numpy_closure(default_set):
    """jit over NumPy arrays captured in a closure traces (it raised TracerArrayConversionError: a NumPy
    waypoint array indexed by a traced index in pad_window); a concrete bad input captured next to a traced
    one raises at trace time (each check runs where its arguments are concrete).  Tracing only here (no
    compile); the slow test below runs it."""
    inst = default_set[1]["base"]
    M = mpc.MPC(max_iter=MAX_ITER, tol=TOL64)
    s0, _, ref_, poly, p = step_args(inst)
    jax.make_jaxpr(lambda c: M.step(s0, c, ref_, poly, p)[0].lam0)(inst["chi0"])
    jax.make_jaxpr(lambda: M.step(*step_args(inst))[0].lam0)()
    bad = dict(inst, i=np.int32(N_T))
    with pytest.raises(mpc.MPCInputError, match="i = "):
        jax.make_jaxpr(lambda c: M.step(s0, c, reference(bad), poly, p)[0].lam0)(inst["chi0"])


@pytest.mark.slow  # its own (unbatched) compilation
def test_mpc_step_jit_over_numpy_closure_runs(default_set, default_results):
    inst = default_set[1]["base"]
    s0, _, ref_, poly, p = step_args(inst)
    out = jax.jit(lambda c: mpc.MPC(max_iter=MAX_ITER, tol=TOL64).step(s0, c, ref_, poly, p)[0])(inst["chi0"])
    ref_o = default_results[1]["base"]
    assert int(out.status) == int(ref_o.status)
    assert np.max(np.abs(np.asarray(out.lam) - ref_o.lam)) <= 1e-10 * max(1.0, np.max(np.abs(ref_o.lam)))


_G = float(P0.vehicle.g)
_BASE = random_instance(np.random.default_rng(11), i=0, hold=False)  # module level: hypothesis re-runs the body


@settings(max_examples=80, deadline=None)
@given(i=st.integers(-3, N_T + 3), mask=st.lists(st.booleans(), min_size=NU_S + 2, max_size=NU_S + 2),
       ties=st.lists(st.integers(0, NU_S), max_size=2),
       az=st.sampled_from([-_G - 1.0, -_G, float(np.nextafter(-_G, 0.0)), -_G + 1e-3, 0.0, 3.0]),
       dT=st.sampled_from([-0.05, 0.0, 5e-324, 1e-3, 0.05, float("nan")]),
       m=st.sampled_from([-1.3, 0.0, 5e-324, 1.3, float("nan")]))
def test_traced_predicate_agrees_with_check_inputs(i, mask, ties, az, dT, m):
    """The two tiers agree: invalid_inputs (what jit sees) holds exactly where check_inputs raises, on
    adversarial inputs (exact ties of consecutive waypoints in and beyond the valid prefix, r''_z at and one
    ulp above -g, dT and m at 0, at the smallest subnormal and NaN); the message names that argument."""
    inst = dict(_BASE, i=np.int32(i), waypoint_mask=np.array(mask))
    wp = _BASE["waypoints"].copy()
    for t in ties:
        wp[t + 1] = wp[t]
    c = _BASE["chi0"].copy()
    c[8] = az
    inst.update(waypoints=wp, chi0=c, params=_BASE["params"].replace(dT=np.float64(dT), m=np.float64(m)))
    ref_ = dataclasses.replace(reference(inst), i=jnp.int32(i))
    bad = {k: bool(v) for k, v in mpc.invalid_inputs(c, ref_, inst["params"]).items()}
    try:
        check(inst)
        raised = None
    except mpc.MPCInputError as e:
        raised = str(e)
    assert (raised is not None) == any(bad.values()), (raised, bad)
    if raised is not None:  # check_inputs reports the first failed check, in this order
        first = next(k for k in ("i", "waypoint_mask", "waypoints", "chi0", "dT", "m") if bad[k])
        assert {"i": "i = ", "waypoint_mask": "waypoint_mask", "waypoints": "waypoints", "chi0": "chi0[8]",
                "dT": "dT", "m": "vehicle.m"}[first] in raised, (first, raised)
