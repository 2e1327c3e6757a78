"""A 3-D view for every plant (issue 21): a run on an ODE plant (no MJCF) records its main
plane in 3-D, with the sets, the certified boxes, the path and the vehicle as a marker
(``safemm.logging.rerun_world.PlaneWorld``)."""

import pytest
import rerun as rr
from _fake_run import fake_run, rrd_entities

from safemm.logging import RerunLogger
from safemm.logging.rerun_world import PlaneWorld


def test_an_ode_recording_holds_3d_entities(tmp_path):
    for system in ("car", "quadrotor"):
        info, gp0, it = fake_run(system, 4)
        assert info.mjcf_path is None and info.plant == "ode"
        rec = rr.RecordingStream(f"test-ode-world-{system}")
        rec.save(str(tmp_path / f"{system}.rrd"))
        lg = RerunLogger(rec)
        lg.begin(info, gp0)
        assert isinstance(lg.world, PlaneWorld)
        for r, g in it:
            lg.log_step(r, g)
        lg.end({})
        ents = rrd_entities(tmp_path / f"{system}.rrd")
        for e in ("world/bodies/ground/boxes", "world/bodies/vehicle/ellipsoids", "world/sets/safe",
                  "world/sets/unsafe", "world/plan/tube", "world/plan/predicted"):
            assert e in ents, (system, e, sorted(k for k in ents if k.startswith("world")))
        # the vehicle is posed at every step, not only at the start
        assert ents["world/bodies/vehicle/ellipsoids"]["rows"] >= 4


@pytest.mark.slow
def test_a_real_ode_run_of_a_declared_system_records_3d_entities(tmp_path):
    import dataclasses
    from pathlib import Path

    from safemm.loop import run_scenario
    from safemm.scenario import load_scenario

    scn = load_scenario(Path(__file__).parent / "scenarios" / "auto" / "rover.toml")
    rec = rr.RecordingStream("test-ode-world-rover")
    rec.save(str(tmp_path / "rover.rrd"))
    run_scenario(dataclasses.replace(scn, max_steps=2), loggers=[RerunLogger(rec)],
                 progress=False)
    ents = rrd_entities(tmp_path / "rover.rrd")
    for e in ("world/bodies/vehicle/ellipsoids", "world/sets/unsafe", "world/plan/predicted"):
        assert e in ents, sorted(k for k in ents if k.startswith("world"))
