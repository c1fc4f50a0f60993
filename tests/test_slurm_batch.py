"""The batch scripts of examples/slurm/ under a real Slurm, as a user submits them.

A one-node cluster on this machine (Debian's slurm-wlm 22.05: slurmctld + slurmd, two CPUs,
with its own munged) is brought up by .ci/slurm/up.sh for this module and torn down by
.ci/slurm/down.sh afterwards; everything it writes is under a temporary directory.  Against it,
from a submit directory that looks like the repository (examples/ and studies/ are links to
it), every test runs studies/quick.toml and checks that the merged results are those of a plain
local `ellipslepc study studies/quick.toml` run: the same packing groups, every dataset bit for
bit and every attribute but the wall times, and the same report (its date and wall-time lines
aside), whatever the route:

* `sbatch examples/slurm/study.sbatch studies/quick.toml` (one MPI job of two ranks; srun
  starts them through PMIx, the only PMI Debian's Open MPI has);
* the job array `slice.sbatch` (two elements, each exactly its own slice of the tasks), then
  `merge.sbatch` with --dependency=afterok;
* `chain.sh` with two pieces, the first one given the time-limit signal (the USR1 of
  `--signal=B:USR1@300`, sent with scancel) in the middle of the study;
* a job cancelled with scancel in the middle of the study and submitted again.

After an interruption the next job runs exactly the tasks whose shards were not on disk: none is
lost and none is run twice.  The scripts' #SBATCH lines are sized for a real cluster (8 nodes x
32 ranks): here, as there, a smaller job is asked for on the command line.

Behind the `slurm` marker: `./run test --slurm` (installs the Debian packages when missing);
the default `./run test` leaves these tests out.  Needs root (slurmd starts the jobs).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest

from ellipslepc.studies import config as study_config

pytestmark = pytest.mark.slurm

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
CI = os.path.join(ROOT, ".ci", "slurm")
STUDY = "quick"
CONFIG = f"studies/{STUDY}.toml"
# one job of two ranks on the one node instead of the scripts' 8 x 32
SMALL = ["--nodes=1", "--ntasks-per-node=2"]
JOB_TIMEOUT = 1800          # seconds; a cold Numba cache costs minutes per process
N_TASKS = len(study_config.expand_tasks(study_config.load_config(
    os.path.join(ROOT, CONFIG))[0]))


# ------------------------------------------------------------------------------- the cluster

class Cluster:
    def __init__(self, path):
        self.path = path
        self.conf = os.path.join(path, "slurm.conf")

    def env(self):
        """The environment of a user who submits: SLURM_CONF of this cluster, the project's
        Python, the Numba cache of this checkout, nothing of an enclosing Slurm job."""
        env = {k: v for k, v in os.environ.items()
               if not k.startswith(("SLURM_", "SBATCH_", "SRUN_", "SALLOC_"))}
        env.update(SLURM_CONF=self.conf, ELLIPSLEPC_PYTHON=sys.executable,
                   NUMBA_CACHE_DIR=os.environ.get("NUMBA_CACHE_DIR",
                                                  os.path.join(ROOT, ".numba_cache")),
                   OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
        return env

    def run(self, args, cwd=None, check=True, timeout=120):
        p = subprocess.run(args, cwd=cwd, env=self.env(), capture_output=True, text=True,
                           timeout=timeout)
        if check:
            assert p.returncode == 0, f"{args}: {p.stdout}{p.stderr}"
        return p

    def sbatch(self, args, cwd):
        """Submit (`sbatch --parsable ARGS`); the job id."""
        return self.run(["sbatch", "--parsable"] + list(args), cwd=cwd).stdout.strip()

    def job(self, jobid):
        """{field: value} of `scontrol -o show job` (finished jobs stay for MinJobAge = 1 h);
        for an array, one dict per element."""
        out = self.run(["scontrol", "-o", "show", "job", str(jobid)]).stdout
        return [dict(f.split("=", 1) for f in line.split() if "=" in f)
                for line in out.splitlines() if line.strip()]

    def active(self, jobid):
        return bool(self.run(["squeue", "-h", "-j", str(jobid), "-o", "%i"],
                             check=False).stdout.strip())

    def wait(self, *jobids, timeout=JOB_TIMEOUT):
        """Wait until the jobs have ended; their records (arrays: every element)."""
        t0 = time.monotonic()
        while any(self.active(j) for j in jobids):
            assert time.monotonic() - t0 < timeout, f"jobs {jobids} still running"
            time.sleep(1)
        return [r for j in jobids for r in self.job(j)]

    def wait_running(self, jobid, timeout=300):
        t0 = time.monotonic()
        while self.job(jobid)[0]["JobState"] != "RUNNING":
            assert time.monotonic() - t0 < timeout, self.job(jobid)
            time.sleep(0.2)


def _ours_left(path):
    """Processes still carrying the marker up.sh gives the daemons of this cluster."""
    mark = f"ELLIPSLEPC_SLURM_DAEMON_OF={path}".encode()
    left = []
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                with open(f"/proc/{p}/environ", "rb") as f:
                    if mark in f.read().split(b"\0"):
                        left.append(int(p))
            except OSError:
                pass
    return left


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    if os.geteuid() != 0:
        pytest.skip("the Slurm tests need root (slurmd starts the jobs)")
    missing = [b for b in ("slurmctld", "slurmd", "sbatch", "munged") if not shutil.which(b)]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (./run test --slurm installs "
                    "slurmctld slurmd slurm-client munge libpmix-dev)")
    path = os.environ.get("ELLIPSLEPC_SLURM_DIR") or str(tmp_path_factory.mktemp("slurm"))
    path = os.path.realpath(path)
    p = subprocess.run([os.path.join(CI, "up.sh"), path], capture_output=True, text=True,
                       timeout=300)
    try:
        assert p.returncode == 0, p.stdout + p.stderr
        assert f"export SLURM_CONF={path}/slurm.conf" in p.stdout
        yield Cluster(path)
    finally:
        d = subprocess.run([os.path.join(CI, "down.sh"), path], capture_output=True, text=True,
                           timeout=300)
        assert d.returncode == 0, d.stderr
        # torn down: no daemon, step daemon or job of this cluster is left running
        assert _ours_left(path) == [], _ours_left(path)
        assert not [f for f in os.listdir(os.path.join(path, "run")) if f.endswith(".pid")]


# ------------------------------------------------------------------------------- reference

@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """A plain local run of the same study: `ellipslepc study studies/quick.toml` (one process,
    no scheduler), results, figures and report in ref/quick/."""
    d = tmp_path_factory.mktemp("local")
    out = d / STUDY / "results.h5"
    os.makedirs(out.parent)
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", NUMBA_NUM_THREADS="1")
    p = subprocess.run([sys.executable, "-m", "ellipslepc", "study", os.path.join(ROOT, CONFIG),
                        "--out", str(out), "--quiet"], cwd=str(d), env=env,
                       capture_output=True, text=True, timeout=JOB_TIMEOUT)
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    return out.parent


def _contents(path):
    """{name: comparable value} of every dataset (dtype, shape, bytes) and attribute of a
    results file; wall times left out."""
    out = {}
    with h5py.File(path, "r") as f:
        for k, v in f.attrs.items():
            if "wall_time" not in k:
                out["@" + k] = repr(v)

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                a = np.asarray(obj[()])
                out[name] = (a.dtype.str, a.shape, a.tobytes())
            for k, v in obj.attrs.items():
                if "wall_time" not in k:
                    out[f"{name}@{k}"] = repr(v)
        f.visititems(visit)
    return out


def _report(path):
    """The report without the lines that differ between runs (date, wall time)."""
    lines = open(path).read().splitlines()
    return [ln for ln in lines if not ln.startswith(("Report generated", "Wall time"))]


def assert_same_as_local(outdir, refdir):
    """The merged results of a Slurm route equal the local run's: the same packing groups,
    every dataset bit for bit, the same attributes, the same report and figures."""
    res, ref = outdir / "results.h5", refdir / "results.h5"
    assert res.is_file() and not os.path.exists(str(res) + ".parts")
    a, b = _contents(res), _contents(ref)
    assert sorted(a) == sorted(b)
    differ = sorted(k for k in a if a[k] != b[k])
    assert not differ, differ[:10]
    with h5py.File(res, "r") as f:
        assert int(f.attrs["n_done"]) == N_TASKS and int(f.attrs["partial"]) == 0
    assert _report(outdir / "report.md") == _report(refdir / "report.md")
    assert sorted(os.listdir(outdir / "figures")) == sorted(os.listdir(refdir / "figures"))


# ------------------------------------------------------------------------------- helpers

@pytest.fixture
def submit_dir(tmp_path):
    """A directory laid out like the repository for `sbatch examples/slurm/... studies/...`;
    the scripts write out/<name>/ here."""
    for name in ("examples", "studies"):
        os.symlink(os.path.join(ROOT, name), tmp_path / name)
    return tmp_path


_TASK = re.compile(r"^\[rank (\d+)\] task (\d+)/(\d+) (\S+/\S+): (.*)$", re.M)


def tasks_started(log):
    """Task indices (0-based) a job's log says it started."""
    return {int(m.group(2)) - 1 for m in _TASK.finditer(log)
            if not m.group(5).startswith(("done in", "FAILED"))}


def shards(outdir):
    parts = outdir / "results.h5.parts"
    return sorted(p for p in os.listdir(parts) if re.fullmatch(r"task\d+\.h5", p)) \
        if parts.is_dir() else []


def shard_tasks(outdir):
    return {int(p[4:9]) for p in shards(outdir)}


def wait_for_shards(cluster, jobid, outdir, n, timeout=JOB_TIMEOUT):
    """Wait until the running job has written at least n shards (and is still running)."""
    t0 = time.monotonic()
    while len(shards(outdir)) < n:
        assert cluster.active(jobid), f"job {jobid} ended before {n} shards: " \
                                      f"{cluster.job(jobid)}"
        assert time.monotonic() - t0 < timeout
        time.sleep(0.1)


def log_of(rec):
    return open(rec["StdOut"]).read()


def assert_one_mpi_world(log, ranks):
    """srun started the ranks as one MPI job (PMIx), not as `ranks` singletons."""
    said = re.findall(r"^study \S+: \d+ tasks on (\d+) rank\(s\)", log, re.M)
    assert said == [str(ranks)], log[-3000:]


# ------------------------------------------------------------------------------- the tests

def test_slurm_srun_starts_mpi_ranks_through_pmix(cluster, tmp_path):
    """Debian's Open MPI 4.1 has PMIx (pmix/ext3x) and no PMI-1/PMI-2: `srun --mpi=pmix`
    makes one MPI world of the tasks; with none or pmi2 every rank aborts in MPI_Init."""
    code = "from mpi4py import MPI; c = MPI.COMM_WORLD; print(c.Get_rank(), c.Get_size())"
    alloc = ["srun", "-N1", "-n2", "--time=2"]
    p = cluster.run(alloc + ["--mpi=pmix", sys.executable, "-c", code], cwd=str(tmp_path))
    assert sorted(p.stdout.split("\n")[:2]) == ["0 2", "1 2"], p.stdout + p.stderr
    # the batch scripts choose it themselves (SLURM_MPI_TYPE), the cluster's default is none
    assert "MpiDefault=none" in open(cluster.conf).read()
    for flavour in ("none", "pmi2"):
        q = cluster.run(alloc + [f"--mpi={flavour}", sys.executable, "-c", code],
                        cwd=str(tmp_path), check=False)
        assert q.returncode != 0 and "2" not in q.stdout.split(), (flavour, q.stdout)


def test_slurm_study_sbatch_equals_local_run(cluster, reference, submit_dir):
    jid = cluster.sbatch(SMALL + ["examples/slurm/study.sbatch", CONFIG], cwd=submit_dir)
    (rec,) = cluster.wait(jid)
    log = log_of(rec)
    assert rec["JobState"] == "COMPLETED" and rec["ExitCode"] == "0:0", log[-3000:]
    assert_one_mpi_world(log, 2)
    assert tasks_started(log) == set(range(N_TASKS))
    outdir = submit_dir / "out" / STUDY
    assert_same_as_local(outdir, reference)
    # a second submission finds the study finished and leaves it alone
    mtime = os.stat(outdir / "results.h5").st_mtime_ns
    jid2 = cluster.sbatch(SMALL + ["examples/slurm/study.sbatch", CONFIG], cwd=submit_dir)
    (rec2,) = cluster.wait(jid2)
    assert rec2["JobState"] == "COMPLETED", log_of(rec2)
    assert "is complete: nothing to do" in log_of(rec2)
    assert os.stat(outdir / "results.h5").st_mtime_ns == mtime


def test_slurm_array_slices_then_merge_equals_local_run(cluster, reference, submit_dir):
    arr = cluster.sbatch(["--array=0-1", "--ntasks=1", "examples/slurm/slice.sbatch", CONFIG],
                         cwd=submit_dir)
    merge = cluster.sbatch([f"--dependency=afterok:{arr}", "examples/slurm/merge.sbatch",
                            CONFIG], cwd=submit_dir)
    elements = cluster.wait(arr)
    (mrec,) = cluster.wait(merge)
    assert len(elements) == 2
    for rec in elements:
        k = int(rec["ArrayTaskId"])
        log = log_of(rec)
        assert rec["JobState"] == "COMPLETED" and rec["ExitCode"] == "0:0", log[-3000:]
        # element k of 2 ran exactly the tasks with index % 2 == k, and merged nothing
        assert tasks_started(log) == {i for i in range(N_TASKS) if i % 2 == k}, log[-2000:]
        assert "not merged yet" in log
    assert mrec["JobState"] == "COMPLETED", log_of(mrec)[-3000:]
    # afterok: the merge started only once both elements had ended
    assert mrec["StartTime"] >= max(r["EndTime"] for r in elements)
    assert tasks_started(log_of(mrec)) == set()          # it only merged
    assert_same_as_local(submit_dir / "out" / STUDY, reference)


def test_slurm_chain_resumes_after_the_time_limit_signal(cluster, reference, submit_dir):
    p = cluster.run([os.path.join("examples", "slurm", "chain.sh"), CONFIG, "2"] + SMALL,
                    cwd=submit_dir)
    jobs = re.findall(r"^job \d+: (\d+)$", p.stdout, re.M)
    assert len(jobs) == 2, p.stdout
    first, second = jobs
    assert cluster.job(second)[0]["Dependency"].startswith(f"afterany:{first}")
    # hold the second piece so that the shards the first one leaves can be looked at
    cluster.run(["scontrol", "hold", second])
    outdir = submit_dir / "out" / STUDY
    cluster.wait_running(first)
    wait_for_shards(cluster, first, outdir, 2)
    # the time-limit warning of --signal=B:USR1@300, now: to the batch shell only
    cluster.run(["scancel", "--batch", "--signal=USR1", first])
    (rec1,) = cluster.wait(first)
    log1 = log_of(rec1)
    assert "time limit near: stopping" in log1
    assert rec1["ExitCode"] == "143:0", (rec1["JobState"], rec1["ExitCode"], log1[-3000:])
    assert "terminated (SIGTERM); finished results are kept" in log1    # the ranks ended
    done = shard_tasks(outdir)
    assert 2 <= len(done) < N_TASKS and not (outdir / "results.h5").exists()
    assert not [f for f in os.listdir(outdir / "results.h5.parts") if ".tmp-" in f]
    cluster.run(["scontrol", "release", second])
    (rec2,) = cluster.wait(second)
    log2 = log_of(rec2)
    assert rec2["JobState"] == "COMPLETED", log2[-3000:]
    assert rec2["StartTime"] >= rec1["EndTime"]
    # the second piece ran exactly the tasks without a shard: none lost, none run twice
    assert tasks_started(log2) == set(range(N_TASKS)) - done
    assert_same_as_local(outdir, reference)


def test_slurm_scancel_mid_study_then_resubmit(cluster, reference, submit_dir):
    jid = cluster.sbatch(SMALL + ["examples/slurm/study.sbatch", CONFIG], cwd=submit_dir)
    outdir = submit_dir / "out" / STUDY
    wait_for_shards(cluster, jid, outdir, 2)
    cluster.run(["scancel", jid])
    (rec,) = cluster.wait(jid)
    assert rec["JobState"] == "CANCELLED", rec
    done = shard_tasks(outdir)
    assert 2 <= len(done) < N_TASKS and not (outdir / "results.h5").exists()
    # the ranks got SIGTERM and unwound: every shard is complete, no temporary is left
    assert not [f for f in os.listdir(outdir / "results.h5.parts") if ".tmp-" in f]
    for name in shards(outdir):
        with h5py.File(outdir / "results.h5.parts" / name, "r") as f:
            assert int(f.attrs["complete"]) == 1
    # submitted again, the same command: it runs what is missing, and only that
    jid2 = cluster.sbatch(SMALL + ["examples/slurm/study.sbatch", CONFIG], cwd=submit_dir)
    (rec2,) = cluster.wait(jid2)
    log2 = log_of(rec2)
    assert rec2["JobState"] == "COMPLETED", log2[-3000:]
    assert_one_mpi_world(log2, 2)
    assert tasks_started(log2) == set(range(N_TASKS)) - done
    assert_same_as_local(outdir, reference)
