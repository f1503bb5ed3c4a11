"""The DEM tool (services/tools/dem): deck generation, resampling, the CSV the detector reads.

No LIGGGHTS run except test_liggghts_end_to_end (skipped when liggghts is not installed).
"""
from __future__ import annotations

import gzip
import json
import math
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from services.jamming_detector.csvio import read_force_csv
from services.tools.dem import deck as D
from services.tools.dem.run import liggghts_binary, read_dem_csv, resample, run_scene

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "dem"


def _scene(**kw) -> D.DemScene:
    return D.DemScene(**{"grain_d_m": 0.007, "cr": 0.02, "revolutions": 1.0, **kw})


def test_deck_has_the_scene():
    sc = _scene(obj=D.DemObject(along_m=0.04, offset_m=0.01))
    files = D.files(sc)
    assert set(files) == {"in.rake", "probe.stl", "object.stl"}
    deck = files["in.rake"]
    for needle in ("pair_style      gran model hertz tangential history rolling_friction cdt",
                   "coefficientRollingFriction", "fix probe all mesh/surface/stress file probe.stl",
                   "move/mesh mesh probe linear/variable v_vx v_vy v_vz", "f_probe[1] f_probe[2] f_probe[3]",
                   f"particles_in_region {sc.n_grains()}", "meshes probe obj", "variable zs equal 2.0*xcm(all,z)",
                   "all gravity 9.81"):
        assert needle in deck, needle
    assert f"run             {sc.spiral_steps}" in deck
    # ${s0} is substituted by LIGGGHTS when the line is read: never inside quotes
    vx = next(line for line in deck.splitlines() if line.startswith("variable vx"))
    assert "${s0}" in vx and '"' not in vx
    for name in ("probe.stl", "object.stl"):
        stl = files[name]
        assert stl.startswith("solid ") and stl.rstrip().endswith("endsolid " + name.split(".")[0])
        assert stl.count("facet normal") == stl.count("endfacet") > 10
    assert D.deck_hash(sc) == D.deck_hash(replace(sc)) != D.deck_hash(replace(sc, seed=2))


def test_scene_geometry():
    sc = _scene()
    assert "object.stl" not in D.files(sc)
    th = np.linspace(0, sc.theta_end, 2001)
    xy = sc.path_xy(th)
    lx, ly = sc.bed_xy
    r = D.PROBE_D_M / 2
    assert xy[:, 0].min() - r >= sc.margin_m - 1e-9 and xy[:, 1].min() - r >= sc.margin_m - 1e-9
    assert lx - (xy[:, 0].max() + r) >= sc.far_margin_m - 1e-9
    assert np.isinf(sc.gap_m(xy)).all() and sc.contact_theta() is None
    # the spiral of shared/trajectory.py: same start, same first direction (+x), circling to +y
    assert np.allclose(xy[0], sc.start_xy) and xy[5, 0] > xy[0, 0] and xy[len(th) // 4, 1] > xy[0, 1]
    hit = replace(sc, revolutions=4, obj=D.DemObject(along_m=0.05))
    c = hit.contact_theta()
    assert c is not None and hit.gap_m(hit.path_xy(np.array([c])))[0] <= 0
    assert hit.theta_stop < hit.theta_end
    with pytest.raises(ValueError):
        replace(sc, depth_m=0.05).validate()
    with pytest.raises(ValueError):
        replace(sc, obj=D.DemObject(along_m=0.05, offset_m=-0.2)).validate()


def _fake_outputs(sc: D.DemScene) -> tuple[np.ndarray, np.ndarray]:
    steps = sc.spiral_first_step + np.arange(sc.output_every, sc.spiral_steps + 1, sc.output_every)
    th = sc.omega * (steps - sc.spiral_first_step) * sc.dt_s
    force = np.column_stack([2.0 + 0.5 * np.sin(th), 0.3 * np.cos(th), np.full(len(th), -0.1)])
    return steps, force


def test_resample_maps_dem_time_to_probe_time(tmp_path):
    from shared.trajectory import period_prior_samples

    sc = _scene(revolutions=2.0)
    steps, force = _fake_outputs(sc)
    tr = resample(sc, steps, force)
    # 2 revolutions at MV 0.1 take 2 eq.-S2 periods of probe time
    assert len(tr) == pytest.approx(2 * period_prior_samples(sc.cr, sc.av, sc.mv), abs=2)
    assert np.all(np.diff(tr.t_s) > 0) and tr.t_s[1] == pytest.approx(1 / 62.5)
    assert tr.f_xy_N.mean() == pytest.approx(np.hypot(force[:, 0], force[:, 1]).mean(), rel=0.02)
    assert not tr.contact.any()
    path = tmp_path / "t.csv"
    tr.to_csv(path)
    back = read_force_csv(str(path))            # the reader of grains calibrate/detect --csv
    assert np.allclose(back.t_s, tr.t_s, atol=1e-4) and np.allclose(back.f_xy, tr.f_xy_N, atol=1e-3)
    header = path.read_text().splitlines()[0].split(",")
    assert header[:5] == ["t_s", "x_m", "y_m", "fx_N", "fy_N"] and "dist_to_object_m" in header and "contact" in header


def test_fixture_round_trips(tmp_path):
    man_path = FIXTURES / "manifest.json"
    if not man_path.exists():
        pytest.skip("no DEM set committed yet")
    man = json.loads(man_path.read_text())
    assert man["liggghts"] and man["traces"]
    name, info = sorted(man["traces"].items())[0]
    gz = FIXTURES / info["file"]
    tr = read_dem_csv(gz)
    assert len(tr) == info["samples"]
    plain = tmp_path / "t.csv"
    with gzip.open(gz, "rb") as src, open(plain, "wb") as dst:
        shutil.copyfileobj(src, dst)
    back = read_force_csv(str(plain))
    assert np.array_equal(back.t_s, tr.t_s) and np.allclose(back.f_xy, tr.f_xy_N, rtol=0, atol=1e-12)
    sc = D.DemScene.from_dict(info["scene"])
    assert D.deck_hash(sc) == info["deck_sha256_16"]
    out = tmp_path / "again.csv.gz"
    tr.to_csv(out)
    again = read_dem_csv(out)
    assert np.array_equal(again.fx_N, tr.fx_N) and np.array_equal(again.contact, tr.contact)
    assert math.isinf(tr.dist_m[0]) == (sc.obj is None)


@pytest.mark.skipif(liggghts_binary() is None, reason="liggghts not installed (apt-get install liggghts)")
def test_liggghts_end_to_end(tmp_path):
    # A few hundred 7 mm grains, one second of probe time at MV 1 (9 cm of path), an object ahead.
    sc = D.DemScene(grain_d_m=0.007, cr=0.01, mv=1.0, revolutions=1.4, depth_m=0.02, bed_height_m=0.03,
                    margin_m=0.012, far_margin_m=0.02, dt_s=1.5e-4, youngs_pa=2.2e6, settle_s=0.2,
                    obj=D.DemObject(along_m=0.035, offset_m=0.0, diameter_m=0.02))
    assert 200 < sc.n_grains() < 800
    tr = run_scene(sc, workdir=tmp_path / "run", keep=True, timeout_s=120)
    assert 40 < len(tr) < 120
    assert np.isfinite(tr.f_xy_N).all() and tr.f_xy_N.mean() > 0.01
    assert tr.contact[-1] and not tr.contact[0]
    assert tr.surface_z_m == pytest.approx(sc.bed_height_m, abs=0.01)
    tr.to_csv(tmp_path / "t.csv")
    assert len(read_force_csv(str(tmp_path / "t.csv")).t_s) == len(tr)


def test_cli_module_writes_a_deck(tmp_path, capsys):
    import argparse

    from services.tools.dem.cmd_dem_trace import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["dem-trace", "--grain-d", "0.007", "--cr", "0.01", "--mv", "0.05",
                              "--object-along", "0.07", "--deck-only", str(tmp_path / "deck")])
    assert args.func(args) == 0
    assert (tmp_path / "deck" / "in.rake").exists() and (tmp_path / "deck" / "object.stl").exists()
    assert "in.rake" in capsys.readouterr().out


def test_bench_proximity_dem_passes_its_options_to_the_judge(tmp_path):
    # `grains bench proximity --dem DIR --warm-start --dem-groups G`: the options reach the judge
    # (a group without calibration rakes is reported, not calibrated; other groups are left out)
    import argparse

    from services.tools.bench.proximity import bench_proximity, bench_proximity_arguments

    man = json.loads((FIXTURES / "manifest.json").read_text())
    keep = {n: info for n, info in man["traces"].items() if info["role"] == "heldout"
            and info["group"] in ("d5.5_cr1", "d7_cr2")}
    for info in keep.values():
        shutil.copy(FIXTURES / info["file"], tmp_path / info["file"])
    (tmp_path / "manifest.json").write_text(json.dumps({**man, "traces": keep}))
    parser = argparse.ArgumentParser()
    bench_proximity_arguments(parser)
    args = parser.parse_args(["--dem", str(tmp_path), "--warm-start", "--dem-groups", "d7_cr2"])
    out = bench_proximity(args)
    assert out["warm_start"] is True
    assert out["groups"] == {"d7_cr2": {"error": "no calibration rakes"}}


def test_every_free_rake_of_a_group_pours_its_own_bed():
    # the old 16-prime table gave seeds s and s + 6 the same primes, so the same bed; the first two
    # batches keep their decks (the manifest's hashes), the rest have primes of their own
    from services.tools.dem.dataset import plan
    from services.tools.dem.deck import OWN_PRIMES_FROM_SEED, _is_prime, _seeds, deck_hash

    assert _seeds(1) == _seeds(7)                      # the legacy table, as the first batches used it
    own = [_seeds(OWN_PRIMES_FROM_SEED + k) for k in range(40)]
    assert len({tuple(p) for p in own}) == 40 and all(_is_prime(p) for ps in own for p in ps)
    assert all(_is_prime(n) == (n > 1 and all(n % d for d in range(2, int(n ** 0.5) + 1))) for n in range(3000))
    man = json.loads((FIXTURES / "manifest.json").read_text())
    beds: dict[str, set] = {}
    for name, group, scene in plan():
        if name in man["traces"]:
            assert man["traces"][name]["deck_sha256_16"] == deck_hash(scene), name
        if "_free" in name:
            beds.setdefault(group, set()).add(tuple(_seeds(scene.seed)))
    assert all(len(b) == 15 for b in beds.values())


def test_bearing_table_bins_by_where_the_object_lies_against_the_motion():
    from services.tools.dem.bearing import bearing_table

    n = 40
    x = np.linspace(0.0, 0.039, n)            # moving +x at 1 mm per sample
    y = np.zeros(n)
    gap = np.full(n, 0.007)                   # always in the 0.5-1 cm bin
    ref = np.ones(4)
    ahead = (x, y, np.full(n, 2.0), gap, 1.0, 0.0)       # object dead ahead: bearing 0
    beside = (x, y, np.full(n, 3.0), gap, 0.02, 1.0)     # to the left: bearing ~90 and up
    out = bearing_table([ahead, beside], ref, first=0, period=4.0)
    mid = out["ratio"][1]
    assert mid[0] == 2.0 and out["samples"][1][0] == n - 4
    assert mid[1] is None and out["ratio"][0] == [None] * 4   # no sample there
    assert out["samples"][1][2] + out["samples"][1][3] == n - 4


def test_bearing_table_stops_at_contact():
    from services.tools.dem.bearing import bearing_table

    n = 20
    x, y = np.linspace(0.0, 0.019, n), np.zeros(n)
    gap = np.r_[np.full(10, 0.007), np.full(10, -0.001)]
    out = bearing_table([(x, y, np.ones(n), gap, 1.0, 0.0)], np.ones(4), first=0, period=4.0)
    assert out["samples"][1][0] == 8          # samples 2..9: before the contact at 10, after the first 2
