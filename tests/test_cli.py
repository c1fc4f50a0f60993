"""Command line: outputs, and bad input as one line with exit status 2 and nothing written."""
import os
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from ellipslepc.cli import main
from ellipslepc.cli.main import build_parser
from ellipslepc.core.packing import CONTACT_MODELS
from ellipslepc.io import read_packing
from ellipslepc.relax.driver import MINIMIZERS, PROTOCOL_MINIMIZERS
from ellipslepc.spectra import SOLVERS


def run_cli(*args):
    p = subprocess.run([sys.executable, "-m", "ellipslepc", *args], capture_output=True, text=True,
                       timeout=600)
    return p.returncode, p.stdout, p.stderr


def test_random_info_matrix_roundtrip(tmp_path, capsys):
    out = tmp_path / "conf.h5"
    assert main(["random", "--dim", "2", "--n", "40", "--alpha", "1.8", "--phi", "0.9",
                 "--seed", "3", "--out", str(out)]) == 0
    pk = read_packing(str(out))
    assert pk.N == 40 and pk.dim == 2 and np.isclose(pk.phi, 0.9)
    assert main(["info", str(out)]) == 0
    assert "/random" in capsys.readouterr().out
    npz = tmp_path / "M.npz"
    assert main(["matrix", str(out), "--which", "M", "--mass-weighted", "--out", str(npz)]) == 0
    M = sp.load_npz(str(npz))
    assert M.shape == (120, 120)
    assert abs(M - M.T).max() == 0
    # the same seed gives the same configuration, bit for bit
    out2 = tmp_path / "conf2.h5"
    assert main(["random", "--dim", "2", "--n", "40", "--alpha", "1.8", "--phi", "0.9",
                 "--seed", "3", "--out", str(out2)]) == 0
    assert np.array_equal(read_packing(str(out2)).position, pk.position)


@pytest.mark.parametrize("args,needle", [
    (["random", "--n", "40", "--alpha", "0.5"], "alpha"),
    (["random", "--n", "40", "--alpha", "nan"], "--alpha"),
    (["random", "--n", "1"], "--n"),
    (["random", "--n", "3", "--phi", "0.9"], "box"),        # box shorter than 4 A_max
    (["random", "--n", "40", "--dim", "4"], "--dim"),
    (["random", "--n", "forty"], "--n"),
])
def test_bad_input_is_one_line_exit_2_nothing_written(tmp_path, args, needle):
    out = tmp_path / "x.h5"
    rc, so, se = run_cli(*args, "--out", str(out))
    assert rc == 2
    lines = se.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], se
    assert "Traceback" not in se
    assert list(tmp_path.iterdir()) == []


def test_bad_files_and_outputs(tmp_path):
    good = tmp_path / "g.h5"
    assert main(["random", "--n", "40", "--out", str(good)]) == 0
    cases = [
        (["info", str(tmp_path / "missing.h5")], "does not exist"),
        (["matrix", str(good), "--out", str(tmp_path / "m.txt")], "suffix"),
        (["matrix", str(good), "--out", str(tmp_path / "nodir" / "m.npz")], "does not exist"),
        (["random", "--n", "40", "--out", str(good)], "exists"),
    ]
    notpk = tmp_path / "not.h5"
    notpk.write_bytes(b"this is not hdf5")
    cases.append((["info", str(notpk)], "not.h5"))
    before = sorted(os.listdir(tmp_path))
    for args, needle in cases:
        rc, so, se = run_cli(*args)
        assert rc == 2, (args, se)
        assert len(se.strip().splitlines()) == 1 and needle in se, (args, se)
        assert "Traceback" not in se
    assert sorted(os.listdir(tmp_path)) == before


def test_petsc_options_are_split_off():
    from ellipslepc.cli.args import split_petsc_args
    ours, petsc = split_petsc_args(["matrix", "f.h5", "-eps_nev", "5", "--out", "x.npz",
                                    "-st_type", "sinvert", "--", "-foo"])
    assert ours == ["matrix", "f.h5", "--out", "x.npz"]
    assert petsc == ["-eps_nev", "5", "-st_type", "sinvert", "-foo"]


def test_choices_are_the_named_constants():
    """--contact, --solver and --minimizer offer the package's named lists (relax: every
    minimiser; pack: the protocol's, all but lbfgs)."""
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    want = dict(contact=CONTACT_MODELS, solver=SOLVERS)
    seen = set()
    for name, p in sub.choices.items():
        for a in p._actions:
            if a.dest in want:
                assert tuple(a.choices) == want[a.dest], (name, a.dest)
                seen.add((name, a.dest))
            if a.dest == "minimizer":
                expect = MINIMIZERS if name == "relax" else PROTOCOL_MINIMIZERS
                assert tuple(a.choices) == expect, name
                seen.add((name, a.dest))
    assert {("pack", "contact"), ("relax", "contact"), ("modes", "solver"),
            ("pack", "minimizer"), ("relax", "minimizer")} <= seen
    assert "lbfgs" in MINIMIZERS and "lbfgs" not in PROTOCOL_MINIMIZERS


def test_every_command_that_writes_has_force():
    """Issue 16: every command with an output (--out, --report, --figures) has --force, and
    --force is documented nowhere without an output to apply to."""
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name, p in sub.choices.items():
        dests = {a.dest for a in p._actions}
        if dests & {"out", "report", "figures"}:
            assert "force" in dests, name
        else:
            assert "force" not in dests, name
    assert {"study", "figures"} <= {n for n, p in sub.choices.items()
                                    if "force" in {a.dest for a in p._actions}}


def test_check_output_refuses_special_files_and_inputs(tmp_path):
    from ellipslepc.cli.args import UsageError, check_output, check_outputs
    f = tmp_path / "f.h5"
    f.write_bytes(b"x")
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    link = tmp_path / "link"
    os.symlink(f, link)
    check_output(str(tmp_path / "new.h5"), False)
    check_output(str(f), True)
    for path, force, inputs, needle in [
            (f, False, (), "exists"), (fifo, True, (), "FIFO"), (link, True, (), "symbolic"),
            (tmp_path, True, (), "directory"), (f, True, (str(f),), "input"),
            (link, True, (str(f),), "input"), (tmp_path / "no" / "x.h5", True, (), "exist"),
            ("", True, (), "empty")]:
        with pytest.raises(UsageError, match=needle):
            check_output(str(path), force, inputs=inputs)
    with pytest.raises(UsageError, match="also the output"):
        check_outputs([("--out", str(tmp_path / "a")), ("--report", str(tmp_path / "a"))], True)
    assert fifo.exists() and link.is_symlink() and f.read_bytes() == b"x"
