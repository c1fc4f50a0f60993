"""Outputs (issue 16): no command replaces a file it did not create without --force, --force
never replaces anything but a regular file, an output is never one of the inputs, side outputs
(report.md, figures/, PETSc's .info) are checked like the main one, and a write failure is one
line naming the path, status 1, with nothing left behind (figures and report together or not
at all).

Every case runs the real command line in a subprocess, as a user would.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import stat
import subprocess
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PY = sys.executable

TINY_STUDY = """name = "tiny"
[study]
dims = [2]
N = [12]
alpha = [1.5]
dphi = [1e-4]
samples = 1
quartic = false
"""


def env():
    e = dict(os.environ)
    e.update(OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
             NUMBA_NUM_THREADS="1", OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1")
    e["PYTHONPATH"] = os.path.join(ROOT, "src") + os.pathsep + e.get("PYTHONPATH", "")
    return e


def cli(*args, cwd=None, timeout=300):
    p = subprocess.run([PY, "-m", "ellipslepc", *map(str, args)], capture_output=True,
                       text=True, timeout=timeout, env=env(), cwd=cwd)
    return p.returncode, p.stdout, p.stderr


def one_line(se):
    lines = [ln for ln in se.strip().splitlines() if ln.strip()]
    return len(lines) == 1 and "Traceback" not in se and "internal error" not in se


def digest(path):
    with open(path, "rb") as fh:
        return hashlib.sha256(fh.read()).hexdigest()


def temporaries(d):
    out = []
    for root, dirs, files in os.walk(d):
        out += [os.path.join(root, f) for f in files + dirs if ".tmp-" in f]
    return out


def build_files(d):
    """A packing file, its modes, a study file and its results file, in the directory d."""
    import pathlib
    d = pathlib.Path(d)
    d.mkdir(parents=True, exist_ok=True)
    good = d / "good.h5"
    rc, so, se = cli("random", "--n", "24", "--phi", "0.8", "--out", good)
    assert rc == 0, se
    modes = d / "modes.h5"
    rc, so, se = cli("modes", good, "--out", modes, "--vectors", "--quiet")
    assert rc == 0, se
    cfg = d / "tiny.toml"
    cfg.write_text(TINY_STUDY)
    res = d / "study" / "res.h5"
    res.parent.mkdir()
    rc, so, se = cli("study", cfg, "--out", res, "--quiet", "--no-figures")
    assert rc == 0, se
    return dict(d=d, good=str(good), modes=str(modes), cfg=str(cfg), res=str(res))


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    return build_files(tmp_path_factory.mktemp("outputs"))


WRITERS = {
    "random": lambda f, out: ["random", "--n", "16", "--out", out],
    "relax": lambda f, out: ["relax", f["good"], "--out", out, "--ftol", "1e-6"],
    "matrix": lambda f, out: ["matrix", f["good"], "--out", out + ".npz"],
    "modes": lambda f, out: ["modes", f["good"], "--out", out + ".h5", "--quiet"],
    "quartic": lambda f, out: ["quartic", f["good"], "--modes-file", f["modes"], "--out",
                               out + ".h5", "--quiet", "--modes", "3", "--deltas", "1e-4",
                               "--network", "fixed"],
    "export": lambda f, out: ["export", f["good"], "--out", out + ".xyz"],
    "study": lambda f, out: ["study", f["cfg"], "--out", out + ".h5", "--quiet",
                             "--no-figures"],
    "pack": lambda f, out: ["pack", "--n", "16", "--out", out + ".h5", "--quiet"],
}
SUFFIX = {"matrix": ".npz", "modes": ".h5", "quartic": ".h5", "export": ".xyz", "study": ".h5",
          "pack": ".h5"}


@pytest.mark.parametrize("cmd", sorted(WRITERS))
@pytest.mark.parametrize("kind", ["fifo", "symlink", "directory"])
def test_force_never_replaces_what_is_not_a_regular_file(files, tmp_path, cmd, kind):
    """`--out NODE --force` onto a FIFO, a symbolic link or a directory: refused in one line,
    status 2, the node untouched (as root, `--out /dev/null --force` replaced /dev/null)."""
    out = str(tmp_path / "node")
    target = out + SUFFIX.get(cmd, "")
    keep = tmp_path / "kept.h5"
    keep.write_bytes(b"keep me")
    if kind == "fifo":
        os.mkfifo(target)
    elif kind == "symlink":
        os.symlink(keep, target)
    else:
        os.mkdir(target)
    rc, so, se = cli(*WRITERS[cmd](files, out), "--force")
    assert rc == 2 and one_line(se), se
    st = os.lstat(target)
    assert {"fifo": stat.S_ISFIFO, "symlink": stat.S_ISLNK, "directory": stat.S_ISDIR}[kind](
        st.st_mode)
    assert keep.read_bytes() == b"keep me"
    assert not temporaries(str(tmp_path)) and not os.path.exists(target + ".parts")


@pytest.mark.parametrize("how", ["same path", "./ path", "hard link", "symbolic link"])
@pytest.mark.parametrize("cmd", ["relax", "modes", "matrix", "export", "quartic"])
def test_an_output_is_never_an_input(files, tmp_path, cmd, how):
    """Even with --force: the input is left as it was."""
    src = tmp_path / "in.h5"
    shutil.copy(files["good"], src)
    before = digest(src)
    suffix = {"matrix": ".npz", "export": ".xyz"}.get(cmd, "")
    if suffix:   # the input must carry the output's suffix: a link with that name
        out = tmp_path / f"in{suffix}"
        os.link(src, out)
    elif how == "same path":
        out = src
    elif how == "./ path":
        out = os.path.join(str(tmp_path), ".", "in.h5")
    elif how == "hard link":
        out = tmp_path / "hard.h5"
        os.link(src, out)
    else:
        out = tmp_path / "sym.h5"
        os.symlink(src, out)
    args = {"relax": ["relax", src, "--out", out],
            "modes": ["modes", src, "--out", out, "--quiet"],
            "matrix": ["matrix", src, "--out", out],
            "export": ["export", src, "--out", out],
            "quartic": ["quartic", files["good"], "--modes-file", src, "--out", out,
                        "--quiet"]}[cmd]
    if cmd == "quartic":
        shutil.copy(files["modes"], src)
        before = digest(src)
    rc, so, se = cli(*args, "--force")
    assert rc == 2 and one_line(se), se
    assert "input" in se or "symbolic link" in se, se
    assert digest(src) == before
    assert not temporaries(str(tmp_path))


def test_study_does_not_replace_a_packing_file(files, tmp_path):
    """`study tiny.toml --out pack.h5` replaced an existing packing file (exit 0)."""
    pk = tmp_path / "pack.h5"
    shutil.copy(files["good"], pk)
    before = digest(pk)
    rc, so, se = cli("study", files["cfg"], "--out", pk, "--quiet", "--no-figures")
    assert rc == 2 and one_line(se) and "exists" in se and "--force" in se, se
    assert digest(pk) == before
    assert not os.path.exists(str(pk) + ".parts")


def test_study_config_is_never_its_output(files, tmp_path):
    cfg = tmp_path / "s.toml"
    shutil.copy(files["cfg"], cfg)
    rc, so, se = cli("study", cfg, "--out", cfg, "--quiet", "--force", "--no-figures")
    assert rc == 2 and one_line(se) and "input" in se, se
    assert cfg.read_text() == TINY_STUDY


def test_figures_report_is_never_the_results_file(files, tmp_path):
    """`figures res.h5 --report res.h5` turned the results file into Markdown."""
    res = tmp_path / "res.h5"
    shutil.copy(files["res"], res)
    before = digest(res)
    for extra in ([], ["--force"]):
        rc, so, se = cli("figures", res, "--report", res, "--quiet", *extra)
        assert rc == 2 and one_line(se) and "input" in se, se
        assert digest(res) == before
    assert sorted(os.listdir(tmp_path)) == ["res.h5"]


@pytest.mark.parametrize("existing", ["report.md", "figures/fig05.png", "figures/fig05.pdf"])
def test_figures_side_outputs_need_force(files, tmp_path, existing):
    """An existing report.md or figure file is not replaced without --force (it was); files
    in figures/ that the command does not write are never touched, with --force either."""
    res = tmp_path / "res.h5"
    shutil.copy(files["res"], res)
    (tmp_path / "figures").mkdir()
    mine = tmp_path / "figures" / "notes.txt"
    mine.write_text("mine")
    old = tmp_path / existing
    old.write_text("old")
    rc, so, se = cli("figures", res, "--quiet")
    assert rc == 2 and one_line(se) and "exists" in se and existing.split("/")[-1] in se, se
    assert old.read_text() == "old" and mine.read_text() == "mine"
    assert not temporaries(str(tmp_path))
    rc, so, se = cli("figures", res, "--quiet", "--force")
    assert rc == 0, se
    assert old.read_bytes() != b"old" and mine.read_text() == "mine"
    assert (tmp_path / "report.md").read_text().startswith("# Study")
    assert not temporaries(str(tmp_path))


def test_study_side_outputs_need_force(files, tmp_path):
    """study draws figures and writes report.md next to the results: existing ones need
    --force (they were replaced silently); with --force the study runs and replaces them."""
    (tmp_path / "report.md").write_text("my notes")
    out = tmp_path / "r.h5"
    rc, so, se = cli("study", files["cfg"], "--out", out, "--quiet")
    assert rc == 2 and one_line(se) and "report.md" in se and "--force" in se, se
    assert (tmp_path / "report.md").read_text() == "my notes"
    assert sorted(os.listdir(tmp_path)) == ["report.md"]


def test_study_rerun_of_a_finished_study_needs_force(files, tmp_path):
    res = tmp_path / "res.h5"
    shutil.copy(files["res"], res)
    before = digest(res)
    rc, so, se = cli("study", files["cfg"], "--out", res, "--quiet", "--no-figures")
    assert rc == 2 and one_line(se) and "exists" in se, se
    assert digest(res) == before


def test_matrix_petsc_info_is_a_side_output(files, tmp_path):
    out = tmp_path / "m.petsc"
    info = tmp_path / "m.petsc.info"
    info.write_text("mine")
    rc, so, se = cli("matrix", files["good"], "--out", out)
    assert rc == 2 and one_line(se) and ".info" in se, se
    assert info.read_text() == "mine" and not out.exists()


def test_figures_output_directory_is_a_file_or_read_only(files, tmp_path):
    """It printed a traceback and exited 0, leaving *.tmp.png files."""
    res = tmp_path / "res.h5"
    shutil.copy(files["res"], res)
    afile = tmp_path / "afile"
    afile.write_text("x")
    rc, so, se = cli("figures", res, "--out", afile, "--quiet")
    assert rc == 2 and one_line(se) and "not a directory" in se, se
    assert afile.read_text() == "x"
    if os.path.isdir("/sys/kernel"):        # a read-only file system (even for root)
        rc, so, se = cli("figures", res, "--out", "/sys/kernel/figs", "--report",
                         tmp_path / "r.md", "--quiet")
        assert rc in (1, 2) and one_line(se) and "/sys/kernel/figs" in se, se
        assert not (tmp_path / "r.md").exists()
    assert sorted(os.listdir(tmp_path)) == ["afile", "res.h5"]


def _small_tmpfs(path, size="64k"):
    os.makedirs(path, exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a small tmpfs here ({p.stderr.strip()[:80]})")
    return str(path)


@pytest.fixture
def full_disk(tmp_path):
    d = _small_tmpfs(tmp_path / "full")
    yield d
    subprocess.run(["umount", d], capture_output=True)


def test_figures_on_a_full_disk_leave_nothing(files, full_disk):
    """Figures and report together or not at all: a full disk is one line with the path,
    status 1, and neither a figure, a report nor a temporary is left."""
    rc, so, se = cli("figures", files["res"], "--out", os.path.join(full_disk, "figs"),
                     "--report", os.path.join(full_disk, "report.md"), "--quiet")
    assert rc == 1 and one_line(se) and full_disk in se, se
    assert os.listdir(full_disk) == []


@pytest.mark.parametrize("cmd", ["matrix-petsc", "matrix-npz", "export", "random", "modes"])
def test_full_disk_is_one_line_with_the_path(files, full_disk, cmd):
    """`matrix --out X.petsc` and `export` on a full disk left temporaries and said
    "internal error"."""
    big = os.path.join(str(files["d"]), "big.h5")
    if not os.path.exists(big):
        rc, so, se = cli("random", "--n", "3000", "--phi", "0.85", "--out", big)
        assert rc == 0, se
    out = os.path.join(full_disk, "out")
    args = {"matrix-petsc": ["matrix", big, "--out", out + ".petsc"],
            "matrix-npz": ["matrix", big, "--out", out + ".npz"],
            "export": ["export", big, "--out", out + ".xyz"],
            "random": ["random", "--n", "3000", "--out", out + ".h5"],
            "modes": ["modes", files["good"], "--out", out + ".h5", "--vectors", "--quiet"]}[cmd]
    if cmd == "modes":
        # fill the disk so that only a little is left for the modes file
        with open(os.path.join(full_disk, "filler"), "wb") as fh:
            fh.write(b"\0" * (60 * 1024))
    rc, so, se = cli(*args)
    assert rc == 1 and one_line(se) and out in se, se
    left = sorted(set(os.listdir(full_disk)) - {"filler"})
    assert left == [], left


def test_launched_ranks_counts_a_pmix_step(monkeypatch):
    """Under ``srun --mpi=pmix`` only the step's task count tells how many ranks there are: without
    it every rank would take the run lock as rank 0 and all but one would refuse."""
    from ellipslepc.cli.args import launched_ranks
    for key in ("OMPI_COMM_WORLD_SIZE", "PMI_SIZE", "PMIX_SIZE", "MPI_LOCALNRANKS",
                "SLURM_STEP_NUM_TASKS"):
        monkeypatch.delenv(key, raising=False)
    assert launched_ranks() == 1
    monkeypatch.setenv("PMIX_RANK", "1")
    monkeypatch.setenv("SLURM_STEP_NUM_TASKS", "2")
    assert launched_ranks() == 2
    monkeypatch.setenv("SLURM_STEP_NUM_TASKS", "x")
    assert launched_ranks() == 1
