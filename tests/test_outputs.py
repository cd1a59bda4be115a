"""Outputs that cannot destroy anything, temporary folders that do not outlive their writer,
and campaign processes: the folder lock, workers that die with their driver, Ray on loopback."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

from exolift.errors import ExoliftError
from exolift.experiments.campaign import backends as be
from exolift.experiments.campaign import state as cstate
from exolift.experiments.campaign.design import CampaignDesign, CampaignError
from exolift.experiments.campaign.runner import run_campaign
from exolift.experiments.cli.main import main
from exolift.io import (
    MARKER,
    OutputError,
    atomic_dir,
    check_output,
    clean_stale,
    read_marker,
    termination_raises,
)

MODEL = ["model", "--height-m", "1.76", "--mass-kg", "72", "--no-boxes"]


def _dead_pid() -> int:
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def _one_line_error(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert err.startswith("exolift: error: ") and "\n" not in err, err
    return err


# ---------------------------------------------------------------------------- refusals


def test_existing_foreign_folder_is_refused_and_survives(tmp_path, capsys):
    x = tmp_path / "x"
    (x / "t").mkdir(parents=True)
    (x / "t" / "a").write_text("precious")
    assert main([*MODEL, "--out", str(x)]) == 2
    err = _one_line_error(capsys)
    assert str(x) in err and "not written by exolift" in err
    assert (x / "t" / "a").read_text() == "precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x"]
    # --overwrite does not make a folder exolift did not write replaceable
    assert main([*MODEL, "--overwrite", "--out", str(x)]) == 2
    assert (x / "t" / "a").read_text() == "precious"


def test_a_file_as_out_is_refused_and_unchanged(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("keep me")
    for extra in ([], ["--overwrite"]):
        assert main([*MODEL, *extra, "--out", str(f)]) == 2
        assert "is a file" in _one_line_error(capsys)
        assert f.read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_current_folder_is_refused_with_nothing_left(tmp_path, monkeypatch, capsys):
    here = tmp_path / "here" / "deeper"
    here.mkdir(parents=True)
    monkeypatch.chdir(here)
    for out in (".", str(here), str(here.parent)):
        assert main([*MODEL, "--overwrite", "--out", out]) == 2
        assert "current folder" in _one_line_error(capsys)
    assert list(here.iterdir()) == [] and [p.name for p in tmp_path.iterdir()] == ["here"]
    assert [p.name for p in here.parent.iterdir()] == ["deeper"]


@pytest.mark.parametrize("where", ["/", "~"])
def test_root_and_home_are_refused(where):
    with pytest.raises(OutputError, match="root folder|home folder"):
        check_output(Path(where).expanduser(), overwrite=True)


def test_parent_not_writable_and_no_space_are_refused_first(tmp_path):
    with pytest.raises(OutputError, match="MB needed"):
        check_output(tmp_path / "big", size_bytes=10**18)
    (tmp_path / "f").write_text("")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        check_output(tmp_path / "f" / "out")
    if os.geteuid() != 0:
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        try:
            with pytest.raises(OutputError, match="cannot write"):
                check_output(ro / "out")
        finally:
            ro.chmod(0o755)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["f"] + ([] if os.geteuid() == 0 else ["ro"])
    )


def test_trial_checks_video_settings_and_out_before_simulating(tmp_path):
    from exolift.experiments.cli.trial import _check_outputs_at_door
    from exolift.experiments.media.video import VideoError

    spec = SimpleNamespace(motion=SimpleNamespace(duration_s=30.0))
    args = SimpleNamespace(out=tmp_path / "t", overwrite=False)
    for fps, size in ((0.0, (640, 480)), (30.0, (641, 480))):
        opts = SimpleNamespace(video=True, video_fps=fps, video_size=size, rerun=False)
        with pytest.raises(VideoError):
            _check_outputs_at_door(args, opts, spec)
    opts = SimpleNamespace(video=False, video_fps=30.0, video_size=(640, 480), rerun=False)
    _check_outputs_at_door(args, opts, spec)
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "mine.txt").write_text("")
    with pytest.raises(OutputError):
        _check_outputs_at_door(args, opts, spec)


# ---------------------------------------------------------------------------- --overwrite


def test_overwrite_replaces_only_what_exolift_wrote(tmp_path):
    out = tmp_path / "out"
    with atomic_dir(out, kind="trial") as d:
        (d / "a.txt").write_text("1")
    info = read_marker(out)
    assert info["written_by"] == "exolift" and info["kind"] == "trial"
    with pytest.raises(OutputError, match="--overwrite"), atomic_dir(out) as d:
        (d / "b.txt").write_text("2")
    assert (out / "a.txt").read_text() == "1"
    with atomic_dir(out, overwrite=True) as d:
        (d / "b.txt").write_text("2")
    assert sorted(p.name for p in out.iterdir()) == [MARKER, "b.txt"]
    # without the marker it is not exolift's any more
    (out / MARKER).unlink()
    with pytest.raises(OutputError, match="not written by exolift"):
        with atomic_dir(out, overwrite=True):
            pass
    assert (out / "b.txt").read_text() == "2"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_model_command_overwrite_end_to_end(tmp_path):
    out = tmp_path / "m"
    cmd = [sys.executable, "-m", "exolift", *MODEL, "--no-exo", "--out", str(out)]
    env = {**os.environ, "MUJOCO_GL": "egl"}
    assert subprocess.run(cmd, capture_output=True, text=True, env=env).returncode == 0
    assert read_marker(out)["kind"] == "model"
    (out / "model.xml").write_text("old")
    res = subprocess.run(cmd, capture_output=True, text=True, env=env)
    assert res.returncode == 2 and "--overwrite" in res.stderr
    assert (out / "model.xml").read_text() == "old"
    res = subprocess.run([*cmd, "--overwrite"], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    assert (out / "model.xml").read_text() != "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


# ---------------------------------------------------------------------------- tmp folders


def test_sigterm_during_a_write_leaves_no_tmp_folder(tmp_path, monkeypatch, capsys):
    """The CLI turns SIGTERM into an exception, so the atomic write cleans up."""
    import exolift.experiments.model_cmd as model_cmd

    seen = []

    def slow_write_model(*, subject, out, overwrite=False, **kw):
        with atomic_dir(out, overwrite=overwrite) as tmp:
            (tmp / "model.xml").write_text("half")
            seen.append(tmp)
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)
        raise AssertionError("not reached")

    monkeypatch.setattr(model_cmd, "write_model", slow_write_model)
    old = signal.getsignal(signal.SIGTERM)
    assert main([*MODEL, "--out", str(tmp_path / "m")]) == 128 + signal.SIGTERM
    assert "SIGTERM" in capsys.readouterr().err
    assert seen and not seen[0].exists()
    assert list(tmp_path.iterdir()) == []
    assert signal.getsignal(signal.SIGTERM) == old  # handlers restored


def test_sigterm_to_a_separate_writer_process(tmp_path):
    script = textwrap.dedent(
        f"""
        import time
        from exolift.io import atomic_dir, termination_raises
        with termination_raises(), atomic_dir({str(tmp_path / "out")!r}) as d:
            (d / "x").write_text("partial")
            print("ready", flush=True)
            time.sleep(30)
        """
    )
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert p.stdout.readline().strip() == "ready"
        assert any(q.name.startswith(".out.tmp-") for q in tmp_path.iterdir())
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=20) != 0
    finally:
        p.kill()
    assert list(tmp_path.iterdir()) == []


def test_termination_raises_only_inside_the_block():
    old = signal.getsignal(signal.SIGTERM)
    with pytest.raises(KeyboardInterrupt, match="SIGTERM"), termination_raises():
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(5)
    assert signal.getsignal(signal.SIGTERM) == old


def test_stale_tmp_folders_of_dead_writers_are_cleaned(tmp_path):
    dead, alive = _dead_pid(), os.getpid()
    stale = tmp_path / f".out.tmp-{dead}-abc"
    live = tmp_path / f".out.tmp-{alive}-def"
    other = tmp_path / f".other.tmp-{dead}-ghi"
    for d in (stale, live, other):
        d.mkdir()
        (d / "f").write_text("")
    with atomic_dir(tmp_path / "out") as d:
        (d / "new").write_text("")
    assert not stale.exists() and live.exists() and other.exists()
    # killed between its two renames: the previous output comes back
    old = tmp_path / f".res.old-{dead}"
    old.mkdir()
    (old / "kept").write_text("1")
    clean_stale(tmp_path / "res")
    assert (tmp_path / "res" / "kept").read_text() == "1" and not old.exists()


# ---------------------------------------------------------------------------- campaigns


def _fake_trial(spec, opts):
    from tests.test_campaign import fake_trial

    return fake_trial(spec, opts)


def _design():
    return CampaignDesign("baseline", "fractional", subjects=1)


def _campaign(out, **kw):
    return run_campaign(
        out, _design(), be.InProcessBackend(), progress=False, trial_fn=_fake_trial, **kw
    )


def test_campaign_refuses_a_folder_exolift_did_not_write(tmp_path):
    out = tmp_path / "c"
    out.mkdir()
    (out / "thesis.tex").write_text("years of work")
    for kw in ({}, {"resume": True}, {"overwrite": True}):
        with pytest.raises(ExoliftError, match="not written by exolift"):
            _campaign(out, analyse=False, **kw)
    assert [p.name for p in out.iterdir()] == ["thesis.tex"]


def test_campaign_folder_is_marked_and_overwrite_starts_again(tmp_path):
    out = tmp_path / "c"
    assert _campaign(out, analyse=False).ok
    assert read_marker(out)["kind"] == "campaign"
    assert not (out / "trials" / MARKER).exists()
    with pytest.raises(CampaignError, match="pass --resume"):
        _campaign(out, analyse=False)
    (out / "extra.txt").write_text("")
    res = _campaign(out, analyse=False, overwrite=True)
    assert res.ok and res.skipped == 0 and not (out / "extra.txt").exists()
    hist = json.loads((out / "campaign.json").read_text())["history"]
    assert [h["action"] for h in hist] == ["start"]


def test_campaign_lock_refuses_a_second_runner_with_its_pid(tmp_path):
    out = tmp_path / "c"
    assert _campaign(out, analyse=False).ok
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys, time\n"
            "from exolift.experiments.campaign.state import campaign_lock\n"
            f"with campaign_lock({str(out)!r}):\n"
            "    print('locked', flush=True)\n"
            "    time.sleep(60)\n",
        ],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout.readline().strip() == "locked"
        with pytest.raises(CampaignError, match=rf"in use .*pid {holder.pid}\b"):
            _campaign(out, analyse=False, resume=True)
        with pytest.raises(CampaignError, match=f"pid {holder.pid}"), cstate.campaign_lock(out):
            pass
    finally:
        holder.kill()
        holder.wait()
    # the lock goes with its holder
    assert _campaign(out, analyse=False, resume=True).skipped == 8


def test_campaign_lock_within_one_process(tmp_path):
    with cstate.campaign_lock(tmp_path / "c") as lock:
        assert lock.read_text().strip() == str(os.getpid())
        with pytest.raises(CampaignError, match=f"pid {os.getpid()}"):
            with cstate.campaign_lock(tmp_path / "c"):
                pass
    with cstate.campaign_lock(tmp_path / "c"):
        pass


# ---------------------------------------------------------------------------- workers


def test_watch_parent_exits_when_the_parent_is_gone():
    exits = []
    be.watch_parent(987654321, interval_s=0.001, exit_fn=exits.append)
    assert exits == [1]
    ppids = iter([42, 42, 42, 1])
    exits.clear()
    be.watch_parent(42, interval_s=0.001, exit_fn=exits.append, getppid=lambda: next(ppids))
    assert exits == [1]


def test_a_spawned_worker_exits_when_its_driver_dies(tmp_path):
    driver = textwrap.dedent(
        """
        import os, time
        from exolift.experiments.campaign.backends import LocalBackend
        b = LocalBackend(1)
        print(b.submit(os.getpid).result(timeout=60), flush=True)
        b.submit(time.sleep, 120)
        time.sleep(120)
        """
    )
    p = subprocess.Popen([sys.executable, "-c", driver], stdout=subprocess.PIPE, text=True)
    try:
        worker = int(p.stdout.readline())
        assert _alive(worker)
        p.kill()
        p.wait()
        deadline = time.monotonic() + 20
        while _alive(worker) and time.monotonic() < deadline:
            time.sleep(0.2)
        assert not _alive(worker), "the worker outlived its driver"
    finally:
        p.kill()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie counts as gone
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


def test_a_local_ray_instance_binds_to_loopback(monkeypatch):
    from tests.test_campaign import _fake_ray_module

    calls = []
    monkeypatch.setitem(sys.modules, "ray", _fake_ray_module(calls))
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    be.RayBackend(2).shutdown()
    init = [c[1] for c in calls if c[0] == "init"][0]
    assert init["_node_ip_address"] == "127.0.0.1" and init["include_dashboard"] is False
    assert init["num_cpus"] == 2 and "address" not in init


def test_bench_out_never_replaces_a_file_exolift_did_not_write(tmp_path, capsys):
    """`exolift bench --out FILE`: a user's file is refused (even with --overwrite), an earlier
    bench file only with --overwrite; both before any benchmark runs."""
    from exolift.experiments.cli import main

    mine = tmp_path / "notes.json"
    mine.write_text('{"my": "data"}')
    assert main(["bench", "--out", str(mine), "--overwrite"]) == 2
    assert mine.read_text() == '{"my": "data"}'
    assert "not written by exolift" in capsys.readouterr().err
    ours = tmp_path / "bench.json"
    ours.write_text('{"versions": {"exolift": "0.1.0"}}')
    assert main(["bench", "--out", str(ours)]) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert main(["bench", "--out", str(tmp_path)]) == 2
    assert ours.read_text() == '{"versions": {"exolift": "0.1.0"}}'
