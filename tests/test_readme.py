"""The README's Python example (the whole pipeline) runs as written and does what it says."""

import pathlib
import re

import numpy as np


def test_readme_python_example_runs():
    text = (pathlib.Path(__file__).parent.parent / "README.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    assert blocks, "README has no python example"
    assert len(blocks[0].strip().splitlines()) <= 15, "the pipeline example must fit in 15 lines"
    ns: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), ns)  # noqa: S102 - our own documentation
    jg, traj, state, records = ns["jg"], ns["traj"], ns["state"], ns["records"]
    assert len(ns["path"].waypoints) >= 2 and jg.ok(ns["path"].status)
    g = ns["p"].guidance
    wp = np.asarray(traj.waypoints)[: int(traj.length)]
    np.testing.assert_allclose(np.diff(np.asarray(traj.arclength)[: int(traj.length)])[:-1],
                               g.nominal_speed * g.n_t * g.dT, rtol=1e-9)  # rows equally spaced in arclength
    # 40 MPC steps flown, every one ok, all but the first warm-started; the UAV moved toward the goal
    assert int(state.s) == 40 and bool(np.all(jg.ok(records.ctrl_status)))
    assert int(np.sum(records.warm_started)) == 39
    x = np.asarray(records.x)
    assert np.linalg.norm(x[-1, :3] - wp[-1]) < np.linalg.norm(x[0, :3] - wp[-1]) - 0.3
