"""Reprocessing sessions on dask.distributed: resumable, idempotent, one writer, a killed worker loses nothing."""

import os
import signal
import threading
import time

import h5py
import numpy as np
import pytest

distributed = pytest.importorskip("distributed", reason="dask[distributed] is not installed (pip install labkit[dask])")

from labkit.campaign.reprocess import estimate, plan, reprocess  # noqa: E402
from labkit.io.session import Session  # noqa: E402
from labkit.synth.camera import CameraSettings, record_impact  # noqa: E402
from labkit.synth.impact import sequence_for  # noqa: E402

FRAMES = (48, 56)  # the drop in view: most frames reconstructed, maybe some flagged
RES = 32  # the coarsest grid reconstruct accepts: plumbing, not accuracy


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    d = tmp_path_factory.mktemp("exp")
    st = CameraSettings(width=160, height=128, mm_per_px=0.04, substrate_row=112.0, frames=58, pre_trigger_frames=50)
    return record_impact(d / "drop", sequence_for("flat"), st, seed=1), st


@pytest.fixture(scope="module")
def client():
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                           silence_logs=50, env={"OMP_NUM_THREADS": "1"})
    c = Client(cluster)
    yield c
    c.close()
    cluster.close()


def _session(tmp_path, export, name="s.h5"):
    hp, st = export
    s = Session.create(tmp_path / name)
    s.write_group("calibration/scale", {}, {"mm_per_px": st.mm_per_px})
    s.add_recording(hp, {"substrate": "SiOx", "alpha_deg": 0.0})
    return s


def _frames(s, where):
    with h5py.File(s.path, "r") as f:
        return sorted(f[where]["frame"][()].tolist())


@pytest.mark.slow
def test_reprocess_two_sessions_resumable_and_idempotent(export, tiny_model, tmp_path, client):
    a, b = _session(tmp_path, export, "a.h5"), _session(tmp_path, export, "b.h5")
    jobs = plan([a.path, b.path], tiny_model, "C", RES, FRAMES)
    assert [len(j.todo) for j in jobs] == [8, 8]
    seen = []
    res = reprocess([a.path, b.path], tiny_model, "C", RES, frames=FRAMES, chunk=4, client=client,
                    progress=lambda d, n: seen.append((d, n)))
    assert res.stored == 16 and seen[-1] == (16, 16)
    for s in (a, b):
        where = res.jobs[0].where
        assert _frames(s, where) == list(range(*FRAMES))
        st = s.frame_status(where)
        assert st.clean and st.complete == set(range(*FRAMES))
        arrays, attrs = s.read_group(where)
        assert arrays["ok"].dtype == bool and arrays["ok"].any()
        # a reconstructed frame has a reason only when a check against the camera failed (suspect)
        assert all((r != "") == bool(c) for r, ok, c in zip(arrays["reason"], arrays["ok"], arrays["checks"]) if ok)
        assert all(r for r, ok in zip(arrays["reason"], arrays["ok"]) if not ok)
        assert np.isfinite(attrs["delta_V"]) and attrs["resolution"] == RES
        meshes = s.section_meshes(where)  # every ok frame has its sections and an existing mesh
        for fr in arrays["frame"][arrays["ok"]]:
            assert (s.path.parent / meshes[int(fr)]).exists()
    # nothing left: a second call stores nothing and changes no row
    before = a.read_group(res.jobs[0].where)[0]["volume_mm3"]
    again = reprocess([a.path, b.path], tiny_model, "C", RES, frames=FRAMES, client=client)
    assert again.stored == 0
    np.testing.assert_array_equal(a.read_group(res.jobs[0].where)[0]["volume_mm3"], before)


@pytest.mark.slow
def test_partial_frame_is_redone_and_dry_run_counts_it(export, tiny_model, tmp_path, client):
    s = _session(tmp_path, export)
    victim = FRAMES[1] - 1
    res = reprocess([s.path], tiny_model, "C", RES, frames=(FRAMES[0], victim), client=client, mesh_root=None)
    where = res.jobs[0].where
    arrays, _ = s.read_group(where)
    row = {k: v[int(np.flatnonzero(arrays["ok"])[0])] for k, v in arrays.items()}
    # an ok row without its sections: what a kill between the two did to format 1 files
    s.append_rows(where, {**row, "frame": victim})
    jobs = plan([s.path], tiny_model, "C", RES, FRAMES)
    assert jobs[0].todo == [victim] and jobs[0].partial == [victim]
    est = estimate(jobs, RES, 2)
    assert est["frames"] == 1 and est["seconds"] > 0 and "earlier frames" in est["source"]
    # the scaling model: past the writer's rate, more workers do not shorten the plan
    from labkit.campaign.reprocess import POOL_STARTUP_S, WORKER_STARTUP_S, WRITER_SECONDS_PER_FRAME

    many = estimate(jobs, RES, 10 ** 6, "cluster")
    assert many["writer_bound"] and many["seconds"] == pytest.approx(WORKER_STARTUP_S + WRITER_SECONDS_PER_FRAME)
    assert estimate(jobs, RES, 10 ** 6)["seconds"] == pytest.approx(POOL_STARTUP_S + WRITER_SECONDS_PER_FRAME)
    with pytest.raises(ValueError, match="where must be one of"):
        estimate(jobs, RES, 2, "moon")
    assert not est["writer_bound"] or est["seconds_per_frame"] / 2 < WRITER_SECONDS_PER_FRAME
    assert s.frame_status(where).partial == {victim}  # the dry run changed nothing
    res2 = reprocess([s.path], tiny_model, "C", RES, frames=FRAMES, client=client, mesh_root=None)
    assert res2.stored == 1
    st = s.frame_status(where)
    assert st.clean and st.complete == set(range(*FRAMES)) and _frames(s, where) == list(range(*FRAMES))


def test_killed_worker_loses_nothing(export, tiny_model, tmp_path, client):
    """SIGKILL a worker while it reconstructs: its frames are redone elsewhere, each stored exactly once."""
    s = _session(tmp_path, export)
    stored = []
    out = {}

    def run():
        out["res"] = reprocess([s.path], tiny_model, "C", RES, frames=FRAMES, chunk=2, client=client,
                               mesh_root=None, progress=lambda d, n: stored.append(d))

    t = threading.Thread(target=run)
    t.start()
    killed = None
    deadline = time.time() + 120
    while killed is None and time.time() < deadline and t.is_alive():
        busy = [w for w, keys in client.processing().items() if keys]
        if stored and stored[-1] >= 2 and busy:
            pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
            os.kill(pid, signal.SIGKILL)
            killed = pid
        time.sleep(0.05)
    t.join(timeout=300)
    assert killed is not None, "no worker was busy to be killed (the run ended too soon)"
    res = out["res"]
    where = res.jobs[0].where
    assert res.stored == len(range(*FRAMES))
    assert _frames(s, where) == list(range(*FRAMES))  # every frame once, none twice
    assert s.frame_status(where).clean
    client.wait_for_workers(2, timeout=60)  # the nanny restarted the killed worker
    # resumable and idempotent: nothing is left, so a second call stores nothing
    assert reprocess([s.path], tiny_model, "C", RES, frames=FRAMES, client=client, mesh_root=None).stored == 0
    assert _frames(s, where) == list(range(*FRAMES))


def test_dry_run_cli_counts_frames_and_changes_nothing(export, tiny_model, tmp_path):
    import json

    from click.testing import CliRunner

    from labkit.cli import cli

    s = _session(tmp_path, export)
    before = s.path.read_bytes()
    r = CliRunner().invoke(cli, ["reprocess", str(s.path), "--model", str(tiny_model), "--resolution", str(RES),
                                 "--frames", "48:56", "--workers", "2", "--dry-run", "--json"])
    assert r.exit_code == 0, r.output
    d = json.loads(r.output)
    assert d["jobs"][0]["todo"] == 8 and d["estimate"]["frames"] == 8 and d["estimate"]["seconds"] > 0
    assert s.path.read_bytes() == before
    r = CliRunner().invoke(cli, ["reprocess", str(s.path), "--workers", "2", "--scheduler", "tcp://x:1"])
    assert r.exit_code != 0 and "exclude each other" in str(r.exception)


def test_reconstruct_repairs_a_partial_frame_and_report_says_so(export, tiny_model, tmp_path):
    """A frame left with its row but without contours is redone by the next reconstruct,
    and until then the report does not call the run complete."""
    from labkit.analysis.reconstruct import reconstruct
    from labkit.campaign.report import collect

    s = _session(tmp_path, export)
    summ = reconstruct(s, ["rec_00001"], tiny_model, "C", RES, frames=FRAMES)["rec_00001"]
    where = f"reconstruction/rec_00001/{summ['run']}"
    assert collect(s)[0]["complete"]
    arrays, _ = s.read_group(where)
    victim = int(arrays["frame"][arrays["ok"]][-1])
    with h5py.File(s.path, "r+") as f:  # what a kill -9 between row and contours left in format 1
        from labkit.io.session import _drop_entries

        cg = f[f"{where}_contours"]
        _drop_entries(cg, [int(np.flatnonzero(cg["frame"][()] == victim)[0])])
    row = collect(s)[0]
    assert not row["complete"] and row["partial_frames"] == [victim]
    reconstruct(s, ["rec_00001"], tiny_model, "C", RES, frames=FRAMES)
    assert s.frame_status(where).clean and _frames(s, where) == list(range(*FRAMES))
    assert collect(s)[0]["complete"]


@pytest.mark.parametrize("where", ["dask workers", "in process"])
def test_reprocess_stores_what_reconstruct_stores(export, tiny_model, tmp_path, client, where, monkeypatch):
    """The same recording and settings through both commands: the same run name, rows (timing aside),
    set-up, geometry and summary, and the carve and view settings honoured by the workers; one
    local worker runs its tasks in this process and stores the same. Without mesh folders the
    frames are measured from their meshes in memory: no mesh file is written, not even a temporary one."""
    import trimesh

    from labkit.analysis.reconstruct import reconstruct
    from labkit.campaign.reprocess import in_process

    def no_file(*args, **kw):
        raise AssertionError("a mesh file was written")

    monkeypatch.setattr(trimesh.Trimesh, "export", no_file)  # in this process: reconstruct, in-process tasks
    frames = (50, 53)
    a, b = _session(tmp_path, export, "a.h5"), _session(tmp_path, export, "b.h5")
    ra = reconstruct(a, ["rec_00001"], tiny_model, "C", RES, frames=frames, carve=False)["rec_00001"]
    kw = {"client": client} if where == "dask workers" else {"workers": 1}
    assert in_process(kw.get("workers"), None, kw.get("client")) == (where == "in process")
    res = reprocess([b.path], tiny_model, "C", RES, frames=frames, mesh_root=None, carve=False, **kw)
    assert res.workers == 1 if where == "in process" else res.workers == 2
    rb = res.summaries[str(b.path)]["rec_00001"]
    assert rb["run"] == ra["run"] and res.jobs[0].options.carve is False
    rows_a, attrs_a = a.read_group(ra["where"])
    rows_b, attrs_b = b.read_group(rb["where"])
    # rows are stored as frames finish (the workers' tasks finish in any order): compare by frame
    rows_a = {k: v[np.argsort(rows_a["frame"], kind="stable")] for k, v in rows_a.items()}
    rows_b = {k: v[np.argsort(rows_b["frame"], kind="stable")] for k, v in rows_b.items()}
    # workers run torch on one thread, this process on two: sums differ in the last bits, nothing
    # more; the surface quantities (sections of the mesh a quarter cell above its base) carry that
    # into the fifth digit
    from labkit.quantities import FRAME_QUANTITIES

    assert np.isfinite(rows_b["apex_height_mm"]).all()  # the workers' frames are measured too
    assert np.isfinite(rows_a["apex_height_mm"]).all()
    for k in rows_a:
        if k != "seconds" and rows_a[k].dtype.kind == "f":
            np.testing.assert_allclose(rows_a[k], rows_b[k], rtol=1e-4 if k in FRAME_QUANTITIES else 1e-6,
                                       equal_nan=True, err_msg=k)
        elif k != "seconds":
            np.testing.assert_array_equal(rows_a[k], rows_b[k], err_msg=k)
    for k in ("spec", "spec_digest", "setup", "view", "geometry", "frames_requested", "mm_per_px_source",
              "crosstalk_source", "dark_source", "V_GT_mm3"):
        assert attrs_a.get(k) == attrs_b.get(k), k
    timing = {"seconds_per_frame", "where"}
    assert _rounded({k: v for k, v in ra.items() if k in rb and k not in timing | {"surface"}}) == \
        _rounded({k: v for k, v in rb.items() if k in ra and k not in timing | {"surface"}})
    assert _rounded(ra["surface"], 3) == _rounded(rb["surface"], 3)  # from the surface quantities above


def _rounded(obj, digits: int = 5):
    """`obj` with every float rounded to `digits` significant digits (for comparing summaries)."""
    if isinstance(obj, float):
        return float(f"{obj:.{digits}g}")
    if isinstance(obj, dict):
        return {k: _rounded(v, digits) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_rounded(v, digits) for v in obj]
    return obj


_NO_DASK = """import sys
sys.modules["distributed"] = None  # as after the plain install: `import distributed` fails
from labkit.cli import main
main(sys.argv[1:])
"""


@pytest.mark.parametrize("args", [["--dry-run"], [], ["--dry-run", "--json"]])
def test_without_dask_a_scheduler_gets_one_line_naming_the_extra_before_any_work(tmp_path, args):
    import subprocess
    import sys

    s = Session.create(tmp_path / "s.h5")
    before = s.path.read_bytes()
    r = subprocess.run([sys.executable, "-c", _NO_DASK, "reprocess", str(s.path), "--scheduler", "tcp://127.0.0.1:1",
                        *args], capture_output=True,
                       text=True, timeout=120, env={**os.environ, "COLUMNS": "60"})
    assert r.returncode == 1, r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""
    assert r.stderr.strip().count("\n") == 0, r.stderr  # one line, not wrapped
    assert r.stderr.startswith("error: labkit reprocess --scheduler needs Dask's distributed scheduler")
    assert r.stderr.strip().endswith('pip install "labkit[dask]"')
    assert s.path.read_bytes() == before  # nothing planned, repaired or written


def test_local_workers_need_no_dask(export, tiny_model, tmp_path):
    """`--workers 2` after the plain install: a pool of two processes reconstructs, this process
    stores each frame once, and the frames are those of one worker in process."""
    import json
    import subprocess
    import sys

    s, one = _session(tmp_path, export), _session(tmp_path, export, "one.h5")
    common = ["--model", str(tiny_model), "--variant", "C", "--resolution", str(RES), "--frames", "50:54", "--no-meshes",
              "--json", "--chunk", "1"]
    r = subprocess.run([sys.executable, "-c", _NO_DASK, "reprocess", str(s.path), "--workers", "2", *common],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["stored"] == 4 and out["workers"] == 2
    ref = subprocess.run([sys.executable, "-c", _NO_DASK, "reprocess", str(one.path), "--workers", "1", *common],
                         capture_output=True, text=True, timeout=300)
    assert ref.returncode == 0, ref.stderr
    where = f"reconstruction/rec_00001/{next(iter(out['summaries'].values()))['rec_00001']['run']}"
    assert _frames(s, where) == [50, 51, 52, 53]
    got, want = s.read_group(where)[0], one.read_group(where)[0]  # rows in the order the tasks finished
    np.testing.assert_allclose(got["volume_mm3"][np.argsort(got["frame"])],
                               want["volume_mm3"][np.argsort(want["frame"])], rtol=1e-5)


def test_one_local_worker_needs_no_dask(export, tiny_model, tmp_path):
    """`--workers 1` after the plain install (no Dask): the frames are reconstructed and stored in
    this process, a second call finds nothing to do, and the dry run estimates without a cluster."""
    import json
    import subprocess
    import sys

    s = _session(tmp_path, export)
    cmd = [sys.executable, "-c", _NO_DASK, "reprocess", str(s.path), "--workers", "1", "--model", str(tiny_model),
           "--variant", "C", "--resolution", str(RES), "--frames", "50:53", "--no-meshes", "--json"]
    dry = subprocess.run(cmd + ["--dry-run"], capture_output=True, text=True, timeout=300)
    assert dry.returncode == 0, dry.stderr
    est = json.loads(dry.stdout)["estimate"]
    assert est["frames"] == 3 and est["seconds"] < 3 * est["seconds_per_frame"] + 1.0  # no cluster's start-up
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["stored"] == 3 and out["workers"] == 1
    assert _frames(s, f"reconstruction/rec_00001/{next(iter(out['summaries'].values()))['rec_00001']['run']}") == \
        [50, 51, 52]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and json.loads(again.stdout)["stored"] == 0


def test_a_second_reprocess_of_a_session_is_refused_not_run_twice(export, tiny_model, tmp_path, client):
    """While one reprocess holds a session (its claim), another is refused at once, naming the
    holder, and stores nothing; once the first is done, the session is free again."""
    from labkit.errors import SessionError
    from labkit.io import store

    s = _session(tmp_path, export, "s.h5")
    before = s.path.read_bytes()
    with store.claim(s.path, "reprocess"):  # as the first reprocess holds it
        with pytest.raises(SessionError, match=r"another labkit runs reprocess on it: held by pid \d+ on .*wait for "
                                               r"it to finish \(its work is not done twice\)"):
            reprocess([s.path], tiny_model, "C", RES, frames=(50, 51), client=client, mesh_root=None)
    assert s.path.read_bytes() == before
    res = reprocess([s.path], tiny_model, "C", RES, frames=(50, 51), client=client, mesh_root=None)
    assert _frames(s, res.summaries[str(s.path)]["rec_00001"]["where"]) == [50]


def test_tasks_run_with_the_threads_asked_and_bad_counts_are_refused(export, tiny_model, tmp_path, client):
    """A given client gets 1 torch thread per task unless `threads` says otherwise; 0 is refused by name."""
    import torch

    from labkit.errors import LabkitError

    def in_tasks():  # read where the tasks run: each worker's executor thread
        ws = list(client.scheduler_info()["workers"])
        return set(client.gather([client.submit(torch.get_num_threads, pure=False, workers=[w]) for w in ws]))

    s = _session(tmp_path, export)
    with pytest.raises(LabkitError, match="threads 0"):
        reprocess([s.path], tiny_model, "C", RES, frames=(48, 50), client=client, threads=0, mesh_root=None)
    reprocess([s.path], tiny_model, "C", RES, frames=(48, 50), chunk=1, client=client, threads=2, mesh_root=None)
    assert 2 in in_tasks()
    s2 = _session(tmp_path, export, "s2.h5")
    reprocess([s2.path], tiny_model, "C", RES, frames=(48, 52), chunk=1, client=client, mesh_root=None)
    assert 1 in in_tasks()
    for w in client.scheduler_info()["workers"]:  # leave the shared cluster as it was
        client.submit(torch.set_num_threads, 1, pure=False, workers=[w]).result()


def test_a_workers_next_task_reuses_the_prepared_sequence(export, tiny_model, monkeypatch):
    """The second task of a recording on a worker skips the preparation and stores what a fresh one would."""
    import importlib

    from labkit.recon import pipeline

    rp = importlib.import_module("labkit.campaign.reprocess")
    from labkit.recon.options import ReconOptions

    hp, st = export
    calls = []
    real = pipeline.prepare_sequence
    monkeypatch.setattr(pipeline, "prepare_sequence", lambda *a, **k: calls.append(1) or real(*a, **k))
    monkeypatch.setattr(rp, "_PREPARED", {})
    opts = ReconOptions(resolution=RES)
    first = rp.reconstruct_chunk(str(hp), str(tiny_model), "C", opts, st.mm_per_px, None, [50, 51], None)
    again = rp.reconstruct_chunk(str(hp), str(tiny_model), "C", opts, st.mm_per_px, None, [52, 53], None)
    assert len(calls) == 1 and again["described"] == first["described"]
    rp._PREPARED.clear()
    fresh = rp.reconstruct_chunk(str(hp), str(tiny_model), "C", opts, st.mm_per_px, None, [52, 53], None)
    assert len(calls) == 2
    assert [f.volume_mm3 for f in again["frames"]] == [f.volume_mm3 for f in fresh["frames"]]
    other = rp.reconstruct_chunk(str(hp), str(tiny_model), "C", opts, st.mm_per_px * 1.1, None, [52], None)
    assert len(calls) == 3 and other["frames"][0].volume_mm3 != fresh["frames"][0].volume_mm3


def test_workers_keep_their_freed_memory(export, tiny_model, tmp_path, client):
    """After a task, each worker that ran one has its allocator's thresholds raised (glibc)."""
    import importlib
    import platform

    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        pytest.skip("glibc's malloc thresholds only")
    device = importlib.import_module("labkit.recon.device")
    s = _session(tmp_path, export)
    reprocess([s.path], tiny_model, "C", RES, frames=(48, 52), chunk=1, client=client, mesh_root=None)
    tuned = client.run(lambda: importlib.import_module("labkit.recon.device")._MALLOC_TUNED)
    assert True in tuned.values() and device.roomy_malloc() is True


def test_a_task_measured_here_or_by_the_client_gives_the_same_surfaces(export, tiny_model):
    """measure=False returns the meshes for the client; measuring them gives the worker's figures."""
    import importlib

    from labkit.analysis.runs import measure_surface
    from labkit.recon.options import ReconOptions

    rp = importlib.import_module("labkit.campaign.reprocess")
    hp, st = export
    opts = ReconOptions(resolution=RES)
    here = rp.reconstruct_chunk(str(hp), str(tiny_model), "C", opts, st.mm_per_px, None, [52, 53], None)
    there = rp.reconstruct_chunk(str(hp), str(tiny_model), "C", opts, st.mm_per_px, None, [52, 53], None,
                                 measure=False)
    assert "meshes" not in here and "surfaces" not in there
    setup = there["described"]["setup"]
    measured = 0
    for fr in there["frames"]:
        a = here["surfaces"][fr.index]
        b = measure_surface(fr, there["meshes"].get(fr.index), setup, RES, None)
        assert (a is None) == (b is None)
        if a is not None:
            measured += 1
            assert a.row() == pytest.approx(b.row(), rel=1e-9, nan_ok=True)
    assert measured  # the drop is in view: some frames have surfaces


def test_one_local_worker_uses_the_plans_model(export, tiny_model, tmp_path, monkeypatch):
    """In process, the tasks reuse the model the plan loaded and checked: one load per call."""
    import importlib

    from labkit.recon import infer

    rp = importlib.import_module("labkit.campaign.reprocess")
    monkeypatch.setattr(rp, "_MODELS", {})
    loads = []
    real = infer.load_model
    monkeypatch.setattr(infer, "load_model", lambda *a, **k: loads.append(a) or real(*a, **k))
    s = _session(tmp_path, export)
    res = reprocess([s.path], tiny_model, "C", RES, workers=1, frames=(50, 52), chunk=1, mesh_root=None)
    assert res.stored == 2 and len(loads) == 1


def test_a_local_clusters_workers_run_without_the_profiler():
    """labkit's LocalCluster (for the cluster path on one machine): its workers' profiler is off."""
    import importlib

    rp = importlib.import_module("labkit.campaign.reprocess")
    c, cluster = rp.local_cluster(1)
    try:
        got = c.run(lambda: importlib.import_module("dask").config.get("distributed.worker.profile.enabled"))
        assert list(got.values()) == [False]
    finally:
        c.close()
        cluster.close()
