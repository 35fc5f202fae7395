"""Temp files of a killed run are recognisable and removed by the next run; temps of
live runs and files that are not this toolkit's temps are kept."""

from __future__ import annotations

import os
import subprocess
import sys
import time

from click.testing import CliRunner

from bddoia_tools.atomic import FOREIGN_TEMP_AGE_S, host_tag, new_temp_dir
from bddoia_tools.cli import cli
from bddoia_tools.tables import TEMP_SUFFIX, new_temp, sweep_stale_temps


def _dead_pid() -> int:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True)
    return int(done.stdout)


def test_temp_names_carry_name_pid_and_host(tmp_path):
    t = new_temp(tmp_path / "manifest.parquet")
    assert t.parent == tmp_path and t.exists()
    assert t.name.startswith(f".manifest.parquet.{os.getpid()}.h{host_tag()}.")
    assert t.name.endswith(TEMP_SUFFIX)
    d = new_temp_dir(tmp_path / "report")
    assert d.is_dir() and d.name.startswith(f".report.{os.getpid()}.h{host_tag()}.")
    assert sweep_stale_temps(tmp_path) == []  # both are this live process's


def test_another_hosts_temp_is_kept_until_it_is_a_day_old(tmp_path):
    # a folder shared over NFS: the other machine's pid cannot be asked from here, so its
    # in-flight temp must survive this machine's sweep even when that pid is dead here
    other = "0000beef" if host_tag() != "0000beef" else "0000cafe"
    dead = _dead_pid()
    theirs = tmp_path / f".manifest.parquet.{dead}.h{other}.ab12_x{TEMP_SUFFIX}"
    theirs_dir = tmp_path / f".report.{dead}.h{other}.cd34{TEMP_SUFFIX}"
    mine_dead = tmp_path / f".train.parquet.{dead}.h{host_tag()}.ef56{TEMP_SUFFIX}"
    theirs.write_bytes(b"x")
    theirs_dir.mkdir()
    (theirs_dir / "index.html").write_bytes(b"x")
    mine_dead.write_bytes(b"x")
    assert sweep_stale_temps(tmp_path) == [mine_dead]  # this host's dead pid: removed
    assert theirs.exists() and theirs_dir.exists()
    later = theirs.stat().st_mtime + FOREIGN_TEMP_AGE_S - 60
    assert sweep_stale_temps(tmp_path, now=later) == []
    much_later = theirs.stat().st_mtime + FOREIGN_TEMP_AGE_S + 60
    assert sweep_stale_temps(tmp_path, now=much_later) == sorted([theirs, theirs_dir])
    assert list(tmp_path.iterdir()) == []


def test_sweep_removes_only_dead_runs_temps(tmp_path):
    dead = _dead_pid()
    stale = tmp_path / f".manifest.parquet.{dead}.h{host_tag()}.ab12_x{TEMP_SUFFIX}"
    live = tmp_path / f".duplicates.parquet.{os.getpid()}.h{host_tag()}.cd34{TEMP_SUFFIX}"
    foreign = [
        tmp_path / f".labels.{dead}.ab12{TEMP_SUFFIX}",  # no host tag: a person's file, not ours
        tmp_path / f".labels.{dead}.h{host_tag()[:7]}.ab12{TEMP_SUFFIX}",  # a short host tag
        tmp_path / f".notes.{dead}.tmp",  # another tool's temp
        tmp_path / f"manifest.parquet.{dead}.ab{TEMP_SUFFIX}",  # no leading dot: not ours
        tmp_path / f".x.notapid.ab{TEMP_SUFFIX}",
        tmp_path / "manifest.parquet",
    ]
    for p in [stale, live, *foreign]:
        p.write_bytes(b"x")
    sub = tmp_path / "sub"
    sub.mkdir()
    deeper = sub / stale.name
    deeper.write_bytes(b"x")  # only the folder itself is swept
    assert sweep_stale_temps(tmp_path) == [stale]
    # a name that is not quite the toolkit's is kept however old it is
    assert sweep_stale_temps(tmp_path, now=time.time() + 2 * FOREIGN_TEMP_AGE_S) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        [live.name, *(p.name for p in foreign), "sub"])
    assert deeper.exists()
    assert sweep_stale_temps(tmp_path / "missing") == []


def test_temp_of_a_process_killed_mid_write_is_swept(tmp_path):
    # a real writer dies (no cleanup, as with SIGKILL) between creating its temp and renaming it
    code = ("import os, sys\nfrom bddoia_tools.tables import new_temp\n"
            "t = new_temp(sys.argv[1]); t.write_bytes(b'half'); print(t, flush=True); os._exit(9)")
    done = subprocess.run([sys.executable, "-c", code, str(tmp_path / "train.parquet")],
                          capture_output=True, text=True, env={**os.environ,
                                                               "PYTHONPATH": os.pathsep.join(sys.path)})
    assert done.returncode == 9
    left = [p.name for p in tmp_path.iterdir()]
    assert len(left) == 1 and left[0].startswith(".train.parquet.")
    assert [p.name for p in sweep_stale_temps(tmp_path)] == left
    assert list(tmp_path.iterdir()) == []


def test_clean_and_splits_rerun_sweep_their_folders(tmp_path):
    root = tmp_path / "ds"
    assert CliRunner().invoke(cli, ["synth", str(root), "--n", "30", "--size", "160x90",
                                    "--workers", "1"]).exit_code == 0
    out = tmp_path / "out"
    dead = _dead_pid()
    out.mkdir()
    (out / "splits").mkdir()
    planted = [out / f".manifest.parquet.{dead}.h{host_tag()}.q1{TEMP_SUFFIX}",
               out / "splits" / f".train.parquet.{dead}.h{host_tag()}.q2{TEMP_SUFFIX}"]
    kept = [out / f".clean_report.json.{os.getpid()}.h{host_tag()}.q3{TEMP_SUFFIX}", out / "my_notes.txt",
            out / "splits" / ".keep.tmp"]
    for p in planted + kept:
        p.write_bytes(b"x")
    res = CliRunner().invoke(cli, ["clean", str(root), "--out", str(out), "--workers", "1"])
    assert res.exit_code == 1 and "did not write (my_notes.txt, splits)" in res.output
    assert all(p.exists() for p in planted + kept)  # a refused run touches nothing
    # with --force clean writes beside the user's files (kept below) and sweeps dead temps
    res = CliRunner().invoke(cli, ["clean", str(root), "--out", str(out), "--workers", "1",
                                   "--force"])
    assert res.exit_code == 0, res.output
    assert not planted[0].exists() and planted[1].exists()  # clean sweeps OUT only
    res = CliRunner().invoke(cli, ["splits", str(out)])
    assert res.exit_code == 0, res.output
    assert not planted[1].exists()
    assert all(p.exists() for p in kept)



def test_synth_builds_in_a_toolkit_temp_and_sweeps_a_killed_runs_stage(tmp_path):
    from bddoia_tools.synth import generate

    dead = _dead_pid()
    stage = tmp_path / f".ds.{dead}.h{host_tag()}.k1{TEMP_SUFFIX}"  # what a SIGKILLed synth leaves beside OUT
    (stage / "data").mkdir(parents=True)
    (stage / "data" / "a.jpg").write_bytes(b"half")
    mine = tmp_path / "mine"  # the user's folder beside OUT is left alone
    mine.mkdir()
    generate(tmp_path / "ds", n=20, size=(64, 36), workers=1)
    assert not stage.exists() and mine.is_dir()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds", "mine"]  # no stage left
