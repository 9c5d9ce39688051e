"""The ``jaxguide`` console script.

Subcommands:
  jaxguide params [--preset tactical|reckless]   print the parameter table
  jaxguide fly [--scenario office|building|house|random] [--preset tactical|reckless] [--params FILE]
               [--start X Y Z] [--goal X Y Z] [--out DIR] [--small] [--max-steps N] ...
               plan (LPA*) and fly (MPC + Bubble Bath + MJX) a tactical path; write trajectory.npz,
               metrics.json and plots into DIR
  jaxguide mission [--scenario two_story|office|house|random] [--preset tactical|reckless] [--seed S]
               [--map FILE [--prior-explored]] [--params FILE] [--out DIR] [--time-limit T] [--small]
               [--profile] ...
               the coverage mission (camera, growing map, Algorithm 3.1, the Replanner, MPC on MJX) until
               MAPPED, no reachable goal or the time limit; write metrics.json, mission.npz and plots
               (--profile: every stage timed alone, profile.json, the dominant stage)
  jaxguide tune --method taguchi|random|grid|gradient --objective SPEC --factors FILE --budget N [--out DIR]
               a study of the factor file's parameters over a built-in case set (tuning.tune)

A bad argument (or a library error: ParameterError, PlanningError, MPCInputError, FlightError, an
unwritable --out) exits with code 2 and one line on stderr naming it; ``fly`` checks its arguments
and that --out is writable before it imports the simulator or flies.

Compilation cache: the subcommands that run JAX (``fly``) keep JAX's persistent compilation cache
(:func:`jaxguide._cache.enable_compile_cache`), so a second run loads its compiled programs instead of
compiling them again.  The folder is ``$JAXGUIDE_COMPILE_CACHE`` if set, else ``$JAX_COMPILATION_CACHE_DIR``
if set, else ``$XDG_CACHE_HOME/jaxguide/jax`` (default ``~/.cache/jaxguide/jax``).  ``--no-compile-cache``
or ``JAXGUIDE_COMPILE_CACHE=0`` turns it off; an unwritable folder gives one warning line and no cache.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile

SCENARIOS = ("office", "building", "house", "random")


class UsageError(ValueError):
    """A bad command-line argument (exit code 2, one line on stderr naming the option)."""


class _Parser(argparse.ArgumentParser):
    # argparse prints the usage and exits; we want one line naming the option and a return code
    def error(self, message):
        raise UsageError(message)


def _check_fly_args(args) -> None:
    """Every argument of ``fly`` that can be checked before anything is imported or flown."""
    if args.scenario not in SCENARIOS:
        raise UsageError(f"argument --scenario: {args.scenario!r} is not one of {', '.join(SCENARIOS)}")
    for name in ("start", "goal"):
        v = getattr(args, name)
        if v is not None and not all(math.isfinite(x) for x in v):
            raise UsageError(f"argument --{name}: must be 3 finite coordinates X Y Z (m), got {v}")
    if getattr(args, "params", None) is not None and not os.path.isfile(args.params):
        raise UsageError(f"argument --params: {args.params!r} is not a file (a parameter file from Params.to_json)")
    if args.max_steps is not None and args.max_steps < 1:
        raise UsageError(f"argument --max-steps: must be an integer >= 1 (MPC steps), got {args.max_steps}")
    _check_out(args.out)


def _check_out(out) -> None:
    """--out: create the folder and a probe file now, not after the whole flight or mission."""
    try:
        os.makedirs(out, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".jaxguide_probe_"):
            pass
    except OSError as e:
        raise UsageError(f"argument --out: {out!r} is not a writable folder ({e.strerror or e})") from e


MISSION_SCENARIOS = ("two_story", "office", "house", "random")


def _check_mission_args(args) -> None:
    """Every argument of ``mission`` that can be checked before JAX is imported."""
    if args.map is None and args.scenario not in MISSION_SCENARIOS:
        raise UsageError(f"argument --scenario: {args.scenario!r} is not one of {', '.join(MISSION_SCENARIOS)}")
    if not (math.isfinite(args.time_limit) and args.time_limit > 0):
        raise UsageError(f"argument --time-limit: must be a number of seconds > 0, got {args.time_limit}")
    if args.seed < 0:
        raise UsageError(f"argument --seed: must be an integer >= 0, got {args.seed}")
    if args.start is not None and not all(math.isfinite(x) for x in args.start):
        raise UsageError(f"argument --start: must be 3 finite coordinates X Y Z (m), got {args.start}")
    for name in ("map", "params"):
        f = getattr(args, name)
        if f is not None and not os.path.isfile(f):
            raise UsageError(f"argument --{name}: {f!r} is not a file")
    if args.prior_explored and args.map is None:
        raise UsageError("argument --prior-explored: needs --map FILE (the explored set stored in it)")
    _check_out(args.out)


def _cmd_mission(args) -> int:
    _check_mission_args(args)
    import jax

    jax.config.update("jax_enable_x64", True)
    _compile_cache(args)
    from jaxguide.params import load, preset
    from sims import mapfile, scenarios
    from sims.mission import run_mission

    params = None if args.params is None else load(args.params, base=preset(args.preset))  # validated on load
    if args.map is not None:
        sc = mapfile.load_map(args.map, prior_explored=args.prior_explored, start=args.start)
        prior = sc.map.explored if args.prior_explored else None
    else:
        sc = scenarios.get(args.scenario, small=args.small)
        if args.start is not None:
            sc.start = __import__("numpy").asarray(args.start, float)
        prior = None
    print(f"jaxguide mission: scenario {sc.name!r}{' (small)' if args.small else ''}, preset {args.preset!r}, "
          f"seed {args.seed}, time limit {args.time_limit:g} s simulated")
    ms = run_mission(sc, args.preset, seed=args.seed, time_limit=args.time_limit, params=params,
                     replan_choice=None if args.replan == "auto" else args.replan,
                     progress=not args.no_progress, out_dir=args.out, prior_explored=prior, animate=args.animate,
                     profile=args.profile)
    m = ms.metrics
    print(f"end: {m.status} at {m.mission_time_s:.2f} s; explored {100 * m.explored_of_observable:.2f}% of the "
          f"observable voxels ({100 * m.explored_of_all:.2f}% of all; unobservable {100 * m.unobservable_share:.2f}%)"
          f", {m.voxels_per_s:.1f} voxels/s; goal points {m.goal_points}, replans {m.replans}")
    print(f"flown {m.distance_flown_m:.2f} m; distance to O mean {m.mean_distance_to_O_m:.2f} "
          f"(std {m.std_distance_to_O_m:.2f}) m, to O as known then {m.mean_distance_to_known_O_m:.2f} "
          f"({m.std_distance_to_known_O_m:.2f}) m; speed {m.mean_speed_mps:.2f} ({m.std_speed_mps:.2f}) m/s; "
          f"max pitch / roll {m.max_pitch_deg:.2f} / {m.max_roll_deg:.2f} deg; min clearance {m.min_clearance_m:.3f} m"
          f"{' COLLISION' if m.collision else ''}")
    print(f"wall {m.wall_time_s:.1f} s (compile ~{m.compile_time_s:.1f} s), cpu {m.cpu_time_s:.1f} s, real-time "
          f"factor {m.real_time_factor:.2f} (load {m.load_average})")
    if ms.profile:
        pr = ms.profile
        print(f"profile (ms per simulated s): {pr['per_sim_s_ms']}; dominant {pr['dominant']}; predicted real-time "
              f"factor {pr['predicted_real_time_factor']} (measured {m.real_time_factor:.2f}); wrote profile.json")
    print(f"wrote {args.out}/metrics.json, mission.npz, mission_top.png, mission_time.png")
    return 0 if not m.collision and m.status != "DIVERGED" else 1


def _cmd_params(args) -> int:
    from jaxguide.params import preset, table, validate

    p = validate(preset(args.preset))
    print(f"jaxguide parameters, preset {args.preset!r}")
    print(table(p))
    return 0


def _compile_cache(args) -> None:
    """Enable the persistent compilation cache unless ``--no-compile-cache`` (see the module docstring)."""
    if getattr(args, "no_compile_cache", False):
        return
    from jaxguide._cache import enable_compile_cache

    enable_compile_cache()


def _add_compile_cache_flag(parser) -> None:
    """The opt-out flag of every subcommand that runs JAX."""
    parser.add_argument("--no-compile-cache", action="store_true",
                        help="do not use JAX's persistent compilation cache (default folder "
                             "$XDG_CACHE_HOME/jaxguide/jax or ~/.cache/jaxguide/jax; JAXGUIDE_COMPILE_CACHE=DIR "
                             "chooses it, JAXGUIDE_COMPILE_CACHE=0 also turns it off)")  # fmt: skip


def _cmd_fly(args) -> int:
    _check_fly_args(args)
    import jax

    jax.config.update("jax_enable_x64", True)  # the flight runs in float64 (MPC to tight tolerances)
    _compile_cache(args)  # before the first compile (JAX reads the setting once)
    # sims is imported lazily: jaxguide itself never imports it (SPEC, Layout)
    from jaxguide.mpc import MPC
    from jaxguide.params import load, preset
    from sims.fly import fly

    params = None if args.params is None else load(args.params, base=preset(args.preset))  # validated on load

    print(f"jaxguide fly: scenario {args.scenario!r}{' (small)' if args.small else ''}, preset {args.preset!r}; "
          "the map is taken as fully explored (camera and online replanning come with the mission)")
    fl = fly(args.scenario, args.preset, start=args.start, goal=args.goal, out_dir=args.out, small=args.small,
             max_steps=args.max_steps, polytopes=args.polytopes, progress=not args.no_progress,
             mpc=MPC(warm_start=not args.cold_start), params=params)
    m = fl.to_dict()
    ft = f"{m['flight_time_s']:.2f} s" if m["reached_goal"] else "not reached"
    print(f"path: {m['path_waypoints']} waypoints, {m['path_length_m']:.2f} m, flown as {m['trajectory_rows']} "
          f"trajectory rows at {m['nominal_speed_mps']} m/s; goal {ft}; "
          f"flown {m['distance_flown_m']:.2f} m in {m['simulated_time_s']:.2f} s simulated")
    print(f"distance to O: mean {m['mean_distance_to_O_m']:.3f} m, std {m['std_distance_to_O_m']:.3f} m; "
          f"min clearance {m['min_clearance_m']:.3f} m (UAV radius {m['uav_radius_m']} m)")
    print(f"max roll {m['max_roll_deg']:.2f} deg, max pitch {m['max_pitch_deg']:.2f} deg; rotor thrust "
          f"[{m['rotor_thrust_min_N']:.2f}, {m['rotor_thrust_max_N']:.2f}] N, "
          f"clamped steps {m['clamped_physics_steps']}")
    ms = lambda v: "n/a" if v is None else f"{v:.1f} ms"  # None: the flight fit in one (compiling) chunk
    it = m["mpc_iterations_mean"]
    print(f"MPC: {m['mpc_steps']} steps ({m['warm_started_mpc_steps']} warm-started), "
          f"{'n/a' if it is None else f'{it:.2f}'} iterations mean (max {m['mpc_iterations_max']}), ok "
          f"{m['ok_mpc_steps']}, not ok {m['not_ok_mpc_steps']}"
          f"{''.join(f', {k} {v}' for k, v in m['mpc_failure_bits'].items())}; loop {ms(m['loop_ms_per_mpc_step'])} "
          f"per MPC step after compile; first chunk after {m['time_to_first_chunk_s']:.1f} s; "
          f"flight wall {m['wall_time_s']:.1f} s")
    if fl.out_dir is not None:
        print(f"wrote {fl.out_dir}/trajectory.npz, metrics.json, flight_3d.png, flight_time.png")
    return 0 if m["reached_goal"] and not m["collision"] else 1


def _cmd_tune(args) -> int:
    if args.budget < 1:
        raise UsageError(f"argument --budget: must be an integer >= 1 (rollouts = rows x cases), got {args.budget}")
    if args.steps < 1 or args.n_noise < 1:
        raise UsageError(f"arguments --steps and --n-noise: must be integers >= 1, got {args.steps}, {args.n_noise}")
    if not os.path.isfile(args.factors):
        raise UsageError(f"argument --factors: {args.factors!r} is not a file (a factor file, see tuning.factors)")
    _check_out(args.out)
    from tuning import objectives

    try:
        objectives.parse(args.objective)
    except ValueError as e:
        raise UsageError(f"argument --objective: {e}") from None
    import jax

    jax.config.update("jax_enable_x64", True)
    _compile_cache(args)
    from tuning.tune import run_tune

    pool = None if args.pool is None else ("auto" if args.pool == "auto" else [s for s in args.pool.split(",") if s])
    r = run_tune(args.method, args.objective, args.factors, args.budget, args.out, cases=args.cases,
                 n_noise=args.n_noise, steps=args.steps, seed=args.seed, pool=pool, progress=not args.no_progress,
                 predict=args.predict)
    b = r["budget"]
    print(f"jaxguide tune: {r['method']}{' ' + r['array'] if 'array' in r else ''}, {b['rows']} rows x {b['cases']} "
          f"cases = {b['rollouts']} rollouts (budget {b['limit']}); case {args.cases}, {args.steps} MPC steps; "
          f"{r['sweep']['compiles']} compile(s), sweep {r['sweep']['wall_s']:.1f} s, total {r['wall_s']:.1f} s")
    print(open(os.path.join(args.out, "confirmation.txt")).read().rstrip())
    extra = {"taguchi": ", response_table.txt, main_effects.png, sn_ratios.png",
             "gradient": ", gradient_loss.png, checkpoint.pkl"}.get(r["method"], "")
    print(f"wrote {args.out}/results.json, best_params.json, confirmation.txt{extra}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="jaxguide", description="Tactical coverage guidance for quadcopters (JAX).")
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    pp = sub.add_parser("params", help="print the parameter table of a preset")
    pp.add_argument("--preset", choices=["tactical", "reckless"], default="tactical")
    pp.set_defaults(func=_cmd_params)
    fp = sub.add_parser("fly", help="plan and fly a tactical path on a built-in scenario")
    fp.add_argument("--scenario", default="office", help="office (default), building, house or random")
    fp.add_argument("--preset", choices=["tactical", "reckless"], default="tactical")
    fp.add_argument("--params", default=None, metavar="FILE",
                    help="parameter file (JSON, Params.to_json); fields it omits come from --preset")
    fp.add_argument("--start", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                    help="start (m); default the scenario's (full office: the high-bay hop (11, 11, 2.8))")
    fp.add_argument("--goal", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None,
                    help="goal (m); default the scenario's (full office: (18, 11, 2.8))")
    fp.add_argument("--out", default="jaxguide_out", help="output folder (default ./jaxguide_out)")
    fp.add_argument("--small", action="store_true", help="the scenario's small variant")
    fp.add_argument("--max-steps", type=int, default=None, help="MPC steps before the time limit")
    fp.add_argument("--polytopes", choices=["bubble_bath", "box"], default="bubble_bath")
    fp.add_argument("--cold-start", action="store_true",
                    help="start every MPC solve cold (default: warm-started from the previous step's solution)")
    fp.add_argument("--no-progress", action="store_true")
    _add_compile_cache_flag(fp)
    fp.set_defaults(func=_cmd_fly)
    mp = sub.add_parser("mission", help="the coverage mission on a built-in scenario or a map file")
    mp.add_argument("--scenario", default="two_story", help="two_story (default), office, house or random")
    mp.add_argument("--preset", choices=["tactical", "reckless"], default="tactical")
    mp.add_argument("--seed", type=int, default=0, help="start pose: 0 the scenario's r0, else a random one")
    mp.add_argument("--map", default=None, help="a map .npz (what sims.scenarios.save writes, or less)")
    mp.add_argument("--prior-explored", action="store_true", help="start from the explored set stored in --map")
    mp.add_argument("--start", type=float, nargs=3, metavar=("X", "Y", "Z"), default=None, help="start (m)")
    mp.add_argument("--params", default=None, help="a parameter file (Params.to_json)")
    mp.add_argument("--out", default="jaxguide_mission", help="output folder (default ./jaxguide_mission)")
    # = sims.mission.TIME_LIMIT (a test checks), literal here: parsing must not import JAX
    mp.add_argument("--time-limit", type=float, default=900.0,
                    help="simulated seconds (default 900, a guard: two_story ends MAPPED at 520-600 s)")
    mp.add_argument("--replan", choices=["auto", "repair", "fresh"], default="auto",
                    help="auto (default): the Replanner picks a D* Lite repair or a fresh A* by predicted work "
                         "(a deterministic figure of node counts, not measured time; equal costs); repair or fresh: "
                         "forced; either way the same seed gives the same metrics.json (its timings apart)")
    mp.add_argument("--small", action="store_true", help="the scenario's small variant")
    mp.add_argument("--animate", action="store_true", help="also write mission_top.gif")
    mp.add_argument("--profile", action="store_true",
                    help="time every stage alone on the last chunk's inputs (profile.json; the dominant stage)")
    mp.add_argument("--no-progress", action="store_true")
    _add_compile_cache_flag(mp)
    mp.set_defaults(func=_cmd_mission)
    tp = sub.add_parser("tune", help="a Taguchi, random, grid or gradient study of the parameters in a factor file")
    tp.add_argument("--method", choices=["taguchi", "random", "grid", "gradient"], default="taguchi",
                    help="taguchi (default), random, grid, or gradient (optax through the MPC and MJX: every factor "
                         "differentiable, tuning.gradient)")
    tp.add_argument("--objective", default="exposure+tracking",
                    help="weighted sum of objectives, e.g. 'exposure+0.5*tracking' (tuning.objectives; smaller is "
                         "better)")
    tp.add_argument("--factors", required=True, metavar="FILE", help="factor file (JSON, see tuning.factors)")
    tp.add_argument("--budget", type=int, required=True, help="rollouts allowed (design rows x cases)")
    tp.add_argument("--out", default="jaxguide_tune", help="output folder (default ./jaxguide_tune)")
    tp.add_argument("--cases", choices=["high_bay"], default="high_bay", help="built-in case set")
    tp.add_argument("--n-noise", type=int, default=2, help="noise cases (outer design), default 2")
    tp.add_argument("--steps", type=int, default=100, help="MPC steps per rollout, default 100 (5 s)")
    tp.add_argument("--seed", type=int, default=0)
    tp.add_argument("--pool", default=None, help="Taguchi: comma-separated factors to pool, or 'auto'")
    tp.add_argument("--predict", default="significant", choices=["significant", "all"],
                    help="Taguchi: the factors summed in the predicted optimum: those significant at alpha = 0.05 "
                         "(default) or every unpooled one")
    tp.add_argument("--no-progress", action="store_true")
    _add_compile_cache_flag(tp)
    tp.set_defaults(func=_cmd_tune)
    return ap


def _one_line(e) -> str:
    return " ".join(str(e).split())


def main(argv=None) -> int:
    """Run the console script; returns the exit code (2 and one line on stderr for a bad argument or input)."""
    ap = build_parser()
    try:
        args = ap.parse_args(argv)
    except UsageError as e:
        cmd = next((a for a in (sys.argv[1:] if argv is None else argv) if a in ("params", "fly", "mission", "tune")),
                   None)
        print(f"jaxguide{' ' + cmd if cmd else ''}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    # the library's named errors are all ValueErrors (ParameterError, PlanningError and its subclasses,
    # MPCInputError, FlightError, UsageError); OSError: --out could not be written
    except (ValueError, OSError) as e:
        print(f"jaxguide {args.cmd}: error: {_one_line(e)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
