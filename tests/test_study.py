"""Studies (issue 6): configuration checks, the runner (resumable, MPI), figures, report, export."""
import dataclasses
import hashlib
import json
import math
import os
import re
import shutil
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from conftest import ROOT, mpi_env

from ellipslepc.analysis import quartic
from ellipslepc.studies import runner as study
from ellipslepc.studies import config as study_config
from ellipslepc.cli import main
from ellipslepc.core.packing import CONTACT_MODELS
from ellipslepc.relax.driver import PROTOCOL_MINIMIZERS
from ellipslepc.spectra import SOLVERS
from ellipslepc.studies.scene import DEFAULT_SCENE_TOML
from ellipslepc.studies import figures as study_figures
from ellipslepc.studies.figures import FIGURES
from ellipslepc.studies.fits import fit_loglog

MPIRUN = shutil.which("mpirun")

TINY = """
name = "tiny"
[study]
dims = [2]
N = [16]
alpha = [1.05, 2.0]
dphi = [1e-5]
samples = 1
quartic = false
"""


def _cfg(tmp_path, text, name="s.toml"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


# ------------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("text, msg", [
    ("name = 'x'\n[study\n", "invalid TOML"),
    (TINY + "\nbogus = 1\n", "unknown key"),
    (TINY.replace("samples = 1", "samples = 1\nfoo = 2"), "unknown key foo"),
    (TINY.replace("dims = [2]", "dims = [4]"), "must be 2 or 3"),
    (TINY.replace("alpha = [1.05, 2.0]", "alpha = [0.5]"), "alpha"),
    (TINY.replace("dphi = [1e-5]", "dphi = [0.7]"), "dphi"),
    (TINY.replace("samples = 1", "samples = 0"), "samples"),
    (TINY.replace("N = [16]", "N = ['a']"), "must be a number"),
    (TINY + "\n[spectra]\nsolver = 'magic'\n", "solver"),
    (TINY + "\n[[series]]\nname = 'b'\nvariants = [{contact = 'xx'}]\n", "contact"),
    (TINY + "\n[[series]]\nname = 'b'\nvariants = [{stop = 'cg'}]\n", "stop: must be 'floor' or"),
    (TINY + "\n[[series]]\nname = 'b'\nvariants = [{stop = 'vtol', minimizer = 'md'}]\n",
     "needs minimizer auto or fire"),
    (TINY + "\n[[series]]\nname = 'b'\nvariants = [{inertia_scale = 0}]\n",
     "inertia_scale: must be > 0"),
    (TINY + "\n[[series]]\nname = 'b'\nvariants = [{inertia_scale = 'beta'}]\n",
     "inertia_scale: must be a positive number or 'alpha'"),
    (TINY + "\n[[series]]\nname = 'b'\nvariants = [{protocol = 'bisect'}]\n",
     "protocol: must be 'paper', 'pressure' or 'regrow'"),
    (TINY.replace("N = [16]", "N = [4]").replace("alpha = [1.05, 2.0]", "alpha = [4.0]"),
     "too small"),
    ("name = 'x'\n", "[study] table"),
])
def test_bad_config_one_line_exit_2_nothing_written(tmp_path, capsys, text, msg):
    cfg = _cfg(tmp_path, text)
    out = tmp_path / "r.h5"
    assert main(["study", cfg, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and msg in err, err
    assert os.listdir(tmp_path) == ["s.toml"]


def test_missing_config_and_bad_results(tmp_path, capsys):
    assert main(["study", str(tmp_path / "none.toml")]) == 2
    assert "no such study file" in capsys.readouterr().err
    bad = tmp_path / "bad.h5"
    bad.write_text("not hdf5")
    assert main(["figures", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not an HDF5 file" in err
    assert main(["figures", str(tmp_path / "missing.h5")]) == 2
    assert sorted(os.listdir(tmp_path)) == ["bad.h5"]


def test_shipped_studies_parse():
    for name in ("quick", "paper-2d", "paper-3d", "paper-2d-n64", "paper-3d-n64",
                 "paper-2d-more-seeds"):
        cfg, _ = study_config.load_config(os.path.join(ROOT, "studies", f"{name}.toml"))
        tasks = study_config.expand_tasks(cfg)
        assert len(tasks) == len({t.name for t in tasks})
        # seed-major: every sample-1 task comes before any sample-2 task of its series
        firsts = [t.index for t in tasks if t.seed == cfg.series[0].seed0]
        assert firsts == list(range(len(firsts)))


def _dict_config_digest(text):
    """config_digest as the dict-based parse_config (before the dataclasses) computed it,
    rebuilt independently of the package: the TOML with the old defaults filled in, the same
    conversions and sorting, then sha256 of the sorted-key JSON without [fits] and description.
    (Only for valid files: no checks.)"""
    raw = tomllib.loads(text)

    def lst(v):
        return v if isinstance(v, list) else [v]

    def variant(v):
        v = dict(dict(label=None, contact="pw", minimizer="auto", vtol=1e-16, ktol=1e-20), **v)
        v["vtol"], v["ktol"] = float(v["vtol"]), float(v["ktol"])
        if v["label"] is None:
            v["label"] = v["contact"].upper() + (
                f" MD K_tol={v['ktol']:.0e}" if v["minimizer"] == "md"
                else f" {v['minimizer']} V_tol={v['vtol']:.0e}")
        return v

    def series(s):
        s = dict(dict(dims=[2], N=[64], alpha=[1.05], dphi=[1e-6], samples=1, seed0=1,
                      variants=None, quartic=True, quartic_dphi=None, label=""), **s)
        dphi = sorted({float(x) for x in lst(s["dphi"])})
        qd = s["quartic_dphi"] if s["quartic_dphi"] is not None else [min(dphi)]
        return dict(name=s["name"], label=s["label"], dims=sorted(set(lst(s["dims"]))),
                    N=sorted(set(lst(s["N"]))), alpha=sorted({float(a) for a in lst(s["alpha"])}),
                    dphi=dphi, samples=s["samples"], seed0=s["seed0"],
                    variants=[variant(v) for v in (s["variants"] if s["variants"] is not None
                                                   else [{}])],
                    quartic=s["quartic"], quartic_dphi=sorted({float(x) for x in lst(qd)}),
                    # a key added since: in the digest only where a file gives it
                    **({"quartic_spread": s["quartic_spread"]} if "quartic_spread" in s else {}))

    cfg = dict(name=raw.get("name", "study"),
               spectra=dict(dict(solver="auto", bins=50, nev=None), **raw.get("spectra", {})),
               quartic=dict(dict(modes=3, above_band=2, per_decade=2, delta_min=1e-9,
                                 delta_max=1e-1, free=True), **raw.get("quartic", {})),
               series=[series(dict(raw["study"], name="main"))]
               + [series(s) for s in raw.get("series", [])])
    return hashlib.sha256(json.dumps(cfg, sort_keys=True).encode()).hexdigest()


@pytest.mark.parametrize("name", ["quick", "paper-2d", "paper-3d", "paper-2d-n64",
                                  "paper-3d-n64", "default-scene", "integers"])
def test_config_digest_is_the_dict_configs(name):
    """A study interrupted before the configuration became dataclasses resumes: its OUT.parts
    manifest holds the digest of the old dict configuration, which must not change."""
    if name == "default-scene":
        text = DEFAULT_SCENE_TOML.format(N=64, alphas="1.05, 2.0", dphis="1e-06, 0.0001",
                                         qdphis="0.0, 1e-06, 0.0001")
    elif name == "integers":    # integers where floats are usual: kept as TOML gave them
        text = (TINY + "[quartic]\ndelta_max = 1\ndelta_min = 1e-3\n[fits]\nalpha_max = 2\n"
                "[[series]]\nname = 'b'\nalpha = [2, 3]\ndphi = 1e-4\nN = 16\ndims = [2, 2]\n"
                "variants = [{vtol = 1, minimizer = 'md', ktol = 1}, {contact = 'gb', "
                "label = 'x'}]\n")
    else:
        with open(os.path.join(ROOT, "studies", f"{name}.toml")) as fh:
            text = fh.read()
    cfg = study_config.parse_config(text)
    assert study_config.config_digest(cfg) == _dict_config_digest(text)
    # [fits] and description do not enter it
    other = dataclasses.replace(cfg, description="x", fits=study_config.FitsConfig(0.1, 0.01))
    assert study_config.config_digest(other) == study_config.config_digest(cfg)


def test_variant_stop_rule_enters_the_digest_only_when_used():
    """stop = "floor" (the default) leaves a file's digest as it was before the key existed;
    stop = "vtol" (the paper's V_tol rule) makes other tasks, hence another digest."""
    digests = {}
    for stop in (None, "floor", "vtol"):
        v = "{vtol = 1e-8}" if stop is None else f"{{vtol = 1e-8, stop = '{stop}'}}"
        cfg = study_config.parse_config(TINY + f"[[series]]\nname = 'b'\nvariants = [{v}]\n")
        assert cfg.series[1].variants[0].stop == (stop or "floor")
        digests[stop] = study_config.config_digest(cfg)
    assert digests[None] == digests["floor"] != digests["vtol"]
    assert digests[None] == _dict_config_digest(TINY + "[[series]]\nname = 'b'\n"
                                                "variants = [{vtol = 1e-8}]\n")
    # likewise inertia_scale: 1 (the default) keeps the digest, 'alpha' or a number change it
    d_is = {}
    for c in (None, "1.0", "'alpha'", "0.5"):
        v = "{vtol = 1e-8}" if c is None else f"{{vtol = 1e-8, inertia_scale = {c}}}"
        cfg = study_config.parse_config(TINY + f"[[series]]\nname = 'b'\nvariants = [{v}]\n")
        var = cfg.series[1].variants[0]
        assert var.inertia_scale == {None: 1.0, "1.0": 1.0, "'alpha'": "alpha", "0.5": 0.5}[c]
        assert ("I x" in var.label) == (c in ("'alpha'", "0.5"))
        d_is[c] = study_config.config_digest(cfg)
    assert d_is[None] == d_is["1.0"] == digests[None]
    assert len({d_is[None], d_is["'alpha'"], d_is["0.5"]}) == 3
    # and the onset protocol: 'paper' (the default) keeps it, another protocol changes it
    d_p = {}
    for p in (None, "paper", "regrow", "pressure"):
        v = "{vtol = 1e-8}" if p is None else f"{{vtol = 1e-8, protocol = '{p}'}}"
        cfg = study_config.parse_config(TINY + f"[[series]]\nname = 'b'\nvariants = [{v}]\n")
        var = cfg.series[1].variants[0]
        assert var.protocol == (p or "paper")
        assert var.label.endswith(" regrow") == (p == "regrow")
        d_p[p] = study_config.config_digest(cfg)
    assert d_p[None] == d_p["paper"] == digests[None]
    assert len({d_p[None], d_p["regrow"], d_p["pressure"]}) == 3
    # the shipped fig18a series minimise to V_tol
    for name in ("paper-2d", "paper-2d-n64"):
        cfg, _ = study_config.load_config(os.path.join(ROOT, "studies", f"{name}.toml"))
        fig18a = [s for s in cfg.series if s.name == "fig18a"][0]
        assert {v.stop for v in fig18a.variants} == {"vtol"}
        assert {v.vtol for v in fig18a.variants} == {1e-16, 1e-8}


def test_config_objects():
    cfg = study_config.parse_config(TINY + "[[series]]\nname = 'b'\nvariants = [{contact = "
                                    "'gb', minimizer = 'md'}, {vtol = 1e-8}]\n")
    assert isinstance(cfg, study_config.StudyConfig)
    assert cfg.spectra == study_config.SpectraConfig() and cfg.fits == study_config.FitsConfig()
    main_, b = cfg.series
    assert main_.name == "main" and main_.alpha == [1.05, 2.0] and main_.quartic is False
    assert main_.variants == [study_config.Variant("PW auto V_tol=1e-16", "pw", "auto", 1e-16,
                                                   1e-20)]
    assert [v.label for v in b.variants] == ["GB MD K_tol=1e-20", "PW auto V_tol=1e-08"]
    assert b.quartic_dphi == [1e-6]
    tasks = study_config.expand_tasks(cfg)
    assert all(isinstance(t.variant, study_config.Variant) for t in tasks)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.name = "other"
    # the TOML keys are the fields
    for cls, keys in ((study_config.Variant, study_config._VARIANT_KEYS),
                      (study_config.Series, set(study_config._SERIES_KEYS) | {"name"}),
                      (study_config.SpectraConfig, study_config._SPECTRA_KEYS),
                      (study_config.QuarticConfig, study_config._QUARTIC_KEYS),
                      (study_config.FitsConfig, study_config._FIT_KEYS)):
        assert {f.name for f in dataclasses.fields(cls)} == set(keys), cls
    # the names come from the packages that own them
    for key, names in (("contact", CONTACT_MODELS), ("minimizer", PROTOCOL_MINIMIZERS)):
        with pytest.raises(study_config.StudyError) as e:
            study_config.parse_config(TINY + f"[[series]]\nname = 'b'\nvariants = [{{{key} = "
                                      "'bogus'}]\n")
        assert all(n in str(e.value) for n in names) and "lbfgs" not in str(e.value)
    with pytest.raises(study_config.StudyError, match="must be auto, dense or slepc"):
        study_config.parse_config(TINY + "[spectra]\nsolver = 'lapack'\n")
    assert SOLVERS == ("auto", "dense", "slepc")


def test_results_config_reparses_the_toml():
    """figures and report read the configuration back from the results file's TOML text."""
    res = study.Results("r.h5", {"config": TINY + "[fits]\nalpha_max = 1.5\n"}, [])
    assert res.config.name == "tiny" and res.config.fits.alpha_max == 1.5


def test_fit_loglog_recovers_exponents():
    rng = np.random.default_rng(1)
    x1 = 10 ** rng.uniform(-8, -2, 60)
    x2 = 10 ** rng.uniform(-3, 0, 60)
    y = 3.0 * x1 ** 0.5 * x2 ** -0.25 * np.exp(0.01 * rng.normal(size=60))
    a, se, n, _ = fit_loglog(y, x1, x2)
    assert n == 60
    assert abs(a[0] - 0.5) < 4 * se[0] + 1e-3 and abs(a[1] + 0.25) < 4 * se[1] + 1e-3
    assert 0 < se[0] < 0.01
    a, se, n, _ = fit_loglog([1.0, 2.0], [1.0, 1.0])   # a constant regressor: no fit
    assert math.isnan(a[0])


# ------------------------------------------------------------------------------- runner

def test_resume_after_stop_does_not_redo_tasks(tmp_path, capsys):
    cfg = _cfg(tmp_path, TINY)
    out = str(tmp_path / "r.h5")
    assert main(["study", cfg, "--out", out, "--max-tasks", "1", "--no-figures",
                 "--quiet"]) == 0
    assert not os.path.exists(out)
    shards = sorted(os.listdir(out + ".parts"))
    assert shards == ["params.json", "task00000.h5"]
    mtime = os.path.getmtime(os.path.join(out + ".parts", "task00000.h5"))
    # a changed configuration is refused while the parts exist
    other = _cfg(tmp_path, TINY.replace("dphi = [1e-5]", "dphi = [1e-4]"), "o.toml")
    assert main(["study", other, "--out", out, "--quiet"]) == 2
    assert "another configuration" in capsys.readouterr().err
    # --partial merges what is done, marked partial
    assert main(["study", cfg, "--out", out, "--partial", "--no-figures", "--quiet"]) == 0
    res = study.read_study(out)
    assert int(res.root["partial"]) == 1 and int(res.root["n_done"]) == 1
    assert os.path.getmtime(os.path.join(out + ".parts", "task00000.h5")) == mtime
    assert main(["study", cfg, "--out", out, "--no-figures", "--quiet"]) == 0
    assert not os.path.exists(out + ".parts")
    res = study.read_study(out)
    assert int(res.root["partial"]) == 0 and int(res.root["n_done"]) == 2
    assert len(res.records) == 4          # 2 alphas x (onset + 1 dphi)
    for r in res.records:
        assert r.attrs["dim"] == 2 and r.attrs["N"] == 16
        assert "eigenvalues" in r.data and "dos" in r.data


def test_pooled_studies_fit_their_packings_together(tmp_path, capsys):
    """figures A B pools a study and its extension with later seeds: the report counts and
    lists the packings of both; a file given twice, shared packings or another analysis are
    refused with one line (exit 2) before anything is written."""
    import h5py
    a_toml = _cfg(tmp_path, TINY, "a.toml")
    b_toml = _cfg(tmp_path, TINY.replace("samples = 1", "samples = 1\nseed0 = 2"), "b.toml")
    a, b = str(tmp_path / "a.h5"), str(tmp_path / "b.h5")
    for cfg, out in ((a_toml, a), (b_toml, b)):
        assert main(["study", cfg, "--out", out, "--no-figures", "--quiet"]) == 0
    ra, rb = study.read_study(a), study.read_study(b)
    pooled = study.read_studies([a, b])
    assert len(pooled.records) == len(ra.records) + len(rb.records) == 8
    assert {r.attrs["seed"] for r in pooled.records} == {1, 2}
    assert int(pooled.root["n_done"]) == 4 and int(pooled.root["partial"]) == 0
    figdir = tmp_path / "figs"
    rep = tmp_path / "pooled.md"
    assert main(["figures", a, b, "--out", str(figdir), "--report", str(rep), "--only",
                 "fig05", "--quiet"]) == 0
    text = rep.read_text()
    assert "Results files (pooled): `a.h5`, `b.h5`; 8 packings from 4 of 4 tasks" in text
    assert "seeds 1-1" in text and "seeds 2-2" in text
    capsys.readouterr()
    # refused: the same file twice, packings in both files, another [spectra]
    shutil.copy(a, tmp_path / "a2.h5")
    c = str(tmp_path / "c.h5")
    shutil.copy(b, c)
    with h5py.File(c, "r+") as f:
        f.attrs["config"] = str(f.attrs["config"]) + "\n[spectra]\nbins = 7\n"
    for args, msg in (([a, a], "given twice"), ([a, str(tmp_path / "a2.h5")], "in both"),
                      ([a, c], "[spectra] differs")):
        before = sorted(os.listdir(tmp_path))
        assert main(["figures", *args, "--out", str(tmp_path / "f2"), "--report",
                     str(tmp_path / "r2.md"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert msg in err and len(err.strip().splitlines()) == 1, err
        assert sorted(os.listdir(tmp_path)) == before


@pytest.mark.skipif(MPIRUN is None, reason="mpirun not installed")
def test_quick_study_end_to_end_on_two_ranks(tmp_path):
    """studies/quick.toml on 2 ranks: every figure (PNG + PDF), a report whose numbers come
    from this run, the scaling-fit table, and an OVITO export of its packings."""
    out = tmp_path / "quick" / "results.h5"
    os.makedirs(out.parent)
    p = subprocess.run([MPIRUN, "-n", "2", sys.executable, "-m", "ellipslepc", "study",
                        os.path.join(ROOT, "studies", "quick.toml"), "--out", str(out)],
                       env=mpi_env(), capture_output=True, text=True, timeout=900,
                       cwd=str(tmp_path))
    assert p.returncode == 0, p.stdout + p.stderr[-3000:]
    assert "task 1/" in p.stderr and "V/N=" in p.stderr       # progress on stderr
    # the ranks take the tasks as they come (claim files): each task ran once, both ranks ran
    done = re.findall(r"\[rank (\d)\] task (\d+)/\d+ \S+: done in", p.stderr)
    assert done and len(done) == len({k for _, k in done}), done
    assert {r for r, _ in done} == {"0", "1"}
    figdir = out.parent / "figures"
    for name in FIGURES:
        for ext in ("png", "pdf"):
            assert (figdir / f"{name}.{ext}").stat().st_size > 1000, name
    report = (out.parent / "report.md").read_text()
    res = study.read_study(str(out))
    assert int(res.root["partial"]) == 0
    n = len(res.records)
    assert f"{n} packings" in report
    assert "Not drawn" not in report
    for name in FIGURES:
        assert f"({os.path.relpath(figdir / (name + '.png'), out.parent)})" in report
    # numbers in the report are this run's: phi_J of each 2D onset packing, mean over samples
    for r in res.records:
        if r.attrs["series"] == "main" and r.attrs["dphi"] == 0:
            assert f"{r.attrs['phi_J']:.5f}" in report
    nz = [bool(r.attrs["nz_rule"]) for r in res.records if r.attrs["alpha"] > 1]
    assert f"{sum(nz)} of {len(nz)} ellipse/ellipsoid packings" in report
    fits = re.findall(r"^\| omega_1 \(2D\) \| .* \| ([-0-9.]+) ± ([0-9.]+) \|", report, re.M)
    assert fits, report
    # every quartic record carries the curves and delta*
    q = [r for r in res.records if "quartic_dV_fixed" in r.data]
    assert q and all(np.isfinite(r.attrs["delta_star_low"]) or r.attrs["alpha"] == 1
                     for r in q)
    # the figures command on its own (a second report elsewhere)
    p = subprocess.run([sys.executable, "-m", "ellipslepc", "figures", str(out), "--out",
                        str(tmp_path / "f2"), "--report", str(tmp_path / "r2.md"), "--quiet",
                        "--only", "fig09,fig15"],
                       env=mpi_env(), capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    assert (tmp_path / "f2" / "fig09.pdf").exists() and (tmp_path / "r2.md").exists()
    assert sorted(os.listdir(tmp_path / "f2")) == ["fig09.pdf", "fig09.png", "fig15.pdf",
                                                   "fig15.png"]
    assert "Scaling laws: ours vs the paper" in (tmp_path / "r2.md").read_text()
    # export for OVITO: frames with the documented columns
    xyz = tmp_path / "q.xyz"
    assert main(["export", str(out), "--out", str(xyz), "--group", "main-3d", "--modes",
                 "2"]) == 0
    lines = xyz.read_text().splitlines()
    N = int(lines[0])
    assert 'pbc="T T T"' in lines[1] and "aspherical_shape:R:3:orientation:R:4" in lines[1]
    assert "mode_1:R:3:mode_1_rot:R:3" in lines[1]
    row = lines[2].split()
    assert len(row) == 1 + 3 + 3 + 4 + 1 + 2 * 6
    quat = np.array(row[7:11], dtype=float)
    assert abs(np.linalg.norm(quat) - 1) < 1e-9
    assert len(lines) % (N + 2) == 0


def test_quaternion_maps_x_onto_axis():
    from ellipslepc.io.xyz import quaternion_from_x
    rng = np.random.default_rng(3)
    mu = rng.normal(size=(20, 3))
    mu /= np.linalg.norm(mu, axis=1)[:, None]
    mu[0] = [-1, 0, 0]
    q = quaternion_from_x(mu)
    for (x, y, z, w), m in zip(q, mu):
        v = np.array([x, y, z])
        ex = np.array([1.0, 0, 0])
        rot = ex + 2 * w * np.cross(v, ex) + 2 * np.cross(v, np.cross(v, ex))
        assert np.allclose(rot, m, atol=1e-12)


# ------------------------------------------------------------------------------- issue 14

def test_paper_2d_extension_pools_with_paper_2d():
    """paper-2d-more-seeds.toml adds seeds 11-20 where alpha - 1 <= 5e-3: the same analysis as
    paper-2d.toml (so figures can pool them) and no task of paper-2d's."""
    ext, _ = study_config.load_config(os.path.join(ROOT, "studies", "paper-2d-more-seeds.toml"))
    base, _ = study_config.load_config(os.path.join(ROOT, "studies", "paper-2d.toml"))
    for key in study.POOLED_ALIKE:
        assert ext.as_dict()[key] == base.as_dict()[key]
    main_ = base.series[0]
    small = [a for a in main_.alpha if a - 1 <= 5e-3 + 1e-12]
    assert sorted(ext.series[0].alpha) == sorted(small)
    seeds = {t.seed for t in study_config.expand_tasks(ext)}
    assert seeds == set(range(main_.seed0 + main_.samples, main_.seed0 + main_.samples + 10))
    names = {t.name for t in study_config.expand_tasks(base)}
    assert not names & {t.name for t in study_config.expand_tasks(ext)}


def test_nz_count_is_also_given_without_the_loose_vtol_packings():
    """The report counts N_z = N_iso - N_c over every ellipse packing, and again without those
    minimised only to a loose V_tol (Fig. 18a: stop = "vtol", V_tol > 1e-16), which the paper
    shows failing; disks are left out of both."""
    from ellipslepc.studies.report import nz_summary

    def rec(alpha, ok, stop="floor", vtol=1e-16):
        return study.Record("g", dict(alpha=alpha, nz_rule=ok, stop=stop, vtol=vtol))
    recs = ([rec(1.05, True)] * 7 + [rec(1.05, False)] + [rec(1.0, False)] * 3
            + [rec(1.05, False, "vtol", 1e-8)] * 4 + [rec(1.05, True, "vtol", 1e-8)]
            + [rec(1.05, True, "vtol", 1e-16)] * 2)
    text = " ".join(nz_summary(study.Results("r.h5", {}, recs)))
    assert "10 of 15 ellipse/ellipsoid packings (66.7%)" in text
    assert "Without the 5 packings minimised only to a loose V_tol" in text
    assert "the count failing): 9 of 10 (90.00%)" in text
    plain = " ".join(nz_summary(study.Results("r.h5", {}, recs[:8])))
    assert "7 of 8" in plain and "loose" not in plain and "misses" not in plain


def test_packings_without_a_zero_count_are_counted_as_misses(tmp_path):
    """The failure list and the packings left out at the zero-mode count come from every
    finished shard, whichever run made it (a resumed study's root listed only its last run's
    failures: paper-2d lost alpha = 1.001 seed 7 that way), and the report's N_z line says
    how many such packings there are and what the rate is with them as misses."""
    import json
    from ellipslepc.studies.report import nz_summary
    from ellipslepc.studies.runner import shard_failures, write_study_groups
    shards = []
    for k, attrs in enumerate([
            dict(complete=1, task="a", skipped_dphi="[]", uncounted_dphi="[]"),
            dict(complete=1, task="b", skipped_dphi="[0.0, 0.001]", uncounted_dphi="[0.0]"),
            dict(complete=1, task="c", failed="zero modes of H: no gap (ratio 6e4)"),
            dict(complete=1, task="d", failed="RuntimeError: something else"),
            dict(complete=1, task="e", skipped_dphi="[1e-07]"),       # an older shard
            # nothing kept: the onset unjammed rungs aside, its two packings left at the count
            dict(complete=1, task="f", failed="no packing to keep: ... at dphi [0.0, 1e-07]",
                 skipped_dphi="[0.0, 1e-07]", uncounted_dphi="[0.0, 1e-07]")]):
        path = str(tmp_path / f"task{k:05d}.h5")
        write_study_groups(path, {}, attrs)
        shards.append(path)
    failed, uncounted = shard_failures(shards)
    assert [t for t, _ in failed] == ["b", "c", "d", "e", "f"]
    assert "dphi [0.001] (not converged or unjammed)" in failed[0][1]
    assert "dphi [0.0] (its zero-mode count of H had no clear gap)" in failed[0][1]
    assert uncounted == [["b", 0.0], ["c", None], ["f", 0.0], ["f", 1e-07]]

    def rec(ok):
        return study.Record("g", dict(alpha=1.05, nz_rule=ok, stop="floor", vtol=1e-16))
    root = dict(uncounted=json.dumps(uncounted[:2]))
    text = " ".join(nz_summary(study.Results("r.h5", root, [rec(True)] * 98)))
    assert "98 of 98" in text
    assert "1 packing(s), 1 whole task(s), each counted as one packing" in text
    assert "b (onset); c (all)" in text and "Counted as misses: 98 of 100 (98.0%)" in text
    # a file merged before `uncounted` existed: the tasks that failed at the count
    old = dict(failed=json.dumps([["c", "zero modes of H: no gap"], ["d", "other"]]))
    assert "98 of 99 (99.0%)" in " ".join(nz_summary(study.Results("r.h5", old, [rec(True)] * 98)))
    # Fig. 18a's loose-V_tol packings aside, the uncounted ones still count as misses there
    loose = study.Record("g", dict(alpha=1.05, nz_rule=False, stop="vtol", vtol=1e-8))
    text = " ".join(nz_summary(study.Results("r.h5", root, [rec(True)] * 98 + [loose] * 3)))
    assert "98 of 101 ellipse/ellipsoid packings (97.0%)" in text and "Without the 3 packings" in text
    assert "98 of 98 (100.00%); with the 2 left out at the count as misses: 98 of 100 (98.00%)" \
        in text
    # ... but not those of a loose-V_tol variant themselves (the study's configuration says)
    cfg = ('name = "t"\n[study]\ndims = [2]\nN = [30]\nalpha = [1.05]\ndphi = [1e-7]\n'
           'samples = 1\nvariants = [{ minimizer = "fire", stop = "vtol", vtol = 1e-8 }, {}]\n')
    names = [t.name for t in study_config.expand_tasks(study_config.parse_config(cfg))]
    assert len(names) == 2 and "_v0_" in names[0]
    root = dict(config=cfg, uncounted=json.dumps([[n, 0.0] for n in names]))
    text = " ".join(nz_summary(study.Results("r.h5", root, [rec(True)] * 98 + [loose] * 3)))
    assert "with the 1 left out at the count as misses: 98 of 99 (98.99%)" in text


def test_quartic_modes_band_and_fit_ranges_in_the_schema():
    cfg = study_config.parse_config(TINY + "[quartic]\nmodes = 'band'\n")
    assert cfg.quartic.modes == study_config.WHOLE_BAND and cfg.quartic.wanted
    assert cfg.quartic.band_modes(57) == 57
    old = study_config.parse_config(TINY + "[quartic]\nmodes = 3\n").quartic
    assert old.band_modes(57) == 3 and old.band_modes(2) == 2 and old.wanted
    assert not study_config.parse_config(TINY + "[quartic]\nmodes = 0\n").quartic.wanted
    for bad in ("'all'", "-1", "2.5", "true"):
        with pytest.raises(study_config.StudyError, match="quartic.modes"):
            study_config.parse_config(TINY + f"[quartic]\nmodes = {bad}\n")
    f = study_config.parse_config(TINY + "[fits]\ndphi_min = 1e-6\n").fits
    assert f.dphi_min == 1e-6 and f.dphi_max is None and study_config.FitsConfig().dphi_min is None
    for bad, msg in (("dphi_min = -1e-7", "dphi_min"), ("dphi_min = 1e-3\ndphi_max = 1e-5",
                                                        "dphi_min must be <= dphi_max"),
                     ("alpha_min = 0.1\nalpha_max = 0.05", "alpha_min must be < alpha_max")):
        with pytest.raises(study_config.StudyError, match=msg):
            study_config.parse_config(TINY + f"[fits]\n{bad}\n")
    # "band" enters the digest as written, like any other value
    assert study_config.config_digest(cfg) == _dict_config_digest(TINY + "[quartic]\nmodes = 'band'\n")


@pytest.mark.parametrize("name", ["paper-2d", "paper-3d"])
def test_paper_scale_studies_analyse_the_whole_quartic_band(name):
    """<delta*> is the paper's mean over the quartic band: the paper-scale studies analyse every
    band mode (before: its three lowest), and the first mode(s) above it."""
    cfg, _ = study_config.load_config(os.path.join(ROOT, "studies", f"{name}.toml"))
    nt = np.arange(3, 3 + 400)               # non-trivial modes after 3 trivial ones
    for nq in (1, 7, 150, 399):
        idx = study.quartic_selection(nt, nq, cfg.quartic)
        band = idx[np.isin(idx, nt[:nq])]
        assert list(band) == list(nt[:nq])
        assert list(idx[~np.isin(idx, nt[:nq])]) == list(nt[nq:nq + cfg.quartic.above_band])
    # the reduced-size studies keep what docs/results/ were run with
    small, _ = study_config.load_config(os.path.join(ROOT, "studies", f"{name}-n64.toml"))
    assert len(study.quartic_selection(nt, 150, small.quartic)) == 3 + small.quartic.above_band


BAND = """
name = "band"
[study]
dims = [2]
N = [16]
alpha = [1.05]
dphi = [1e-6]
samples = 1
quartic_dphi = [1e-6]
[spectra]
solver = "dense"
[quartic]
modes = "band"
above_band = 1
per_decade = 1
delta_min = 1e-8
delta_max = 1e-2
"""


@pytest.fixture(scope="module")
def band_task():
    cfg = study_config.parse_config(BAND)
    task, = study_config.expand_tasks(cfg)
    groups, _, skipped, _ = study.run_task(task, cfg)
    assert not skipped
    return task, groups


def test_task_stores_the_asked_alpha(band_task):
    task, groups = band_task
    for ds, at in groups.values():
        assert at["alpha"] == task.alpha == 1.05                # the value asked, exactly
        b = ds["semi_axes"]
        assert np.max(np.abs(b[:, 0] / b[:, 1] - 1.05)) > 0      # A/B is 1.05 to round-off only


def test_delta_star_is_the_mean_over_every_band_mode(band_task):
    _, groups = band_task
    ds, at = groups["/" + band_task[0].name + "/dphi1e-06"]
    nq = int(at["n_quartic"])
    assert nq >= 4
    band = np.asarray(ds["quartic_quartic_band"], dtype=bool)
    assert band.sum() == nq and at["n_modes_quartic"] == nq + 1      # + the first above it
    star = np.asarray(ds["quartic_delta_star"]) / at["delta_unit"]
    assert np.isfinite(star[band]).sum() >= nq - 1
    assert at["delta_star_low"] == pytest.approx(np.nanmean(star[band]), rel=1e-12)
    # and not the mean of the three lowest (what the shipped paper configurations did)
    assert at["delta_star_low"] != pytest.approx(np.nanmean(star[band][:3]), rel=1e-6)


# ------------------------------------------------------------------------------- issue 14, item 8

SPREAD = BAND.replace('name = "band"', 'name = "spread"') + """
[[series]]
name = "fig20"
N = [16]
alpha = [1.05]
dphi = [1e-6]
quartic_spread = 3
"""


def test_quartic_spread_in_the_schema_and_the_digest():
    cfg = study_config.parse_config(SPREAD)
    main_, fig20 = cfg.series
    assert main_.quartic_spread is None and fig20.quartic_spread == 3
    assert [t.quartic_spread for t in study_config.expand_tasks(cfg)] == [None, 3]
    assert study_config.config_digest(cfg) == _dict_config_digest(SPREAD)
    other = study_config.parse_config(SPREAD.replace("quartic_spread = 3", "quartic_spread = 4"))
    assert study_config.config_digest(other) != study_config.config_digest(cfg)
    for bad in ("0", "2.5", "'band'"):
        with pytest.raises(study_config.StudyError, match="quartic_spread"):
            study_config.parse_config(SPREAD.replace("quartic_spread = 3",
                                                     f"quartic_spread = {bad}"))


def test_quartic_spread_selection_spans_the_band():
    q = study_config.parse_config(SPREAD).quartic
    nt = np.arange(3, 3 + 400)
    idx = study.quartic_selection(nt, 150, q, spread=4)
    assert list(idx) == list(quartic.band_spread(nt, 150, 4))
    assert idx[0] == nt[0] and idx[-1] == nt[149] and len(idx) == 4
    assert list(study.quartic_selection(nt, 0, q, spread=4)) == [nt[0]]     # no band


@pytest.mark.parametrize("name", ["paper-2d", "paper-2d-n64"])
def test_paper_2d_studies_have_the_fig20_series(name):
    """Fig. 20 at the paper's setting: N = 240 (paper-2d), alpha = 1.002, dphi = 1e-8, modes
    across the quartic band, the free network on."""
    cfg, _ = study_config.load_config(os.path.join(ROOT, "studies", f"{name}.toml"))
    s, = [x for x in cfg.series if x.name == "fig20"]
    assert s.alpha == [1.002] and s.quartic_dphi == [1e-8] and s.dims == [2]
    assert s.quartic and s.quartic_spread >= 4 and cfg.quartic.free
    if name == "paper-2d":
        assert s.N == [240]


def test_spread_task_analyses_modes_across_the_band():
    cfg = study_config.parse_config(SPREAD)
    task = [t for t in study_config.expand_tasks(cfg) if t.series == "fig20"][0]
    groups, _, skipped, _ = study.run_task(task, cfg)
    assert not skipped
    ds, at = groups["/" + task.name + "/dphi1e-06"]
    nq = int(at["n_quartic"])
    nt = np.nonzero(~np.asarray(ds["trivial"], dtype=bool))[0]
    assert nq > 3
    np.testing.assert_array_equal(ds["quartic_mode_index"], quartic.band_spread(nt, nq, 3))
    assert np.all(ds["quartic_quartic_band"])


def _quartic_record(series, modes, early, N=240, alpha=1.002, dphi=1e-8):
    """A record with the quartic curves of band modes `modes` (delta* = 1e-3, Eq. 22 on the
    fixed network); the modes in `early` form a new contact at 0.1 delta*, the others at
    5 delta*, and the free network adds (delta - delta_c)^2 / 2N after it."""
    d = np.logspace(-8, -1, 15)
    K = len(modes)
    star = np.full(K, 1e-3)
    w2 = np.full(K, 1e-7)
    c4 = w2 / (2 * N * star ** 2)                      # delta* = omega / sqrt(2 N c4)
    fixed = 0.5 * w2[:, None] * d ** 2 / N + c4[:, None] * d ** 4
    first = np.where(np.isin(modes, early), 0.1, 5.0) * star
    past = d[None, :] > first[:, None]
    free = fixed + np.where(past, 0.5 * (d[None, :] - first[:, None]) ** 2 / N, 0.0)
    data = dict(quartic_mode_index=np.asarray(modes), quartic_delta=d, quartic_dV_fixed=fixed,
                quartic_dV_free=free, quartic_n_new=past.astype(int),
                quartic_first_new_contact_delta=first, quartic_quartic_band=np.ones(K, bool),
                quartic_delta_star=star)
    attrs = dict(series=series, task=f"{series}/t", dim=2, N=N, alpha=alpha, dphi=dphi,
                 delta_unit=1.0)
    return study.Record(f"/{series}/t/dphi{dphi:.3g}", attrs, data)


def test_fig20_draws_the_fig20_series_and_its_early_contact_modes(tmp_path):
    """Fig. 20 uses the series fig20 (not the main series), and of its analysed band modes
    those whose first new contact is below delta* (App. A), filled up to four."""
    modes = list(range(10, 18))
    recs = [_quartic_record("main", [3, 4, 5], early=[]),
            _quartic_record("fig20", modes, early=[11, 14, 16])]
    files, note = study_figures.fig20(study.Results("x.h5", {}, recs), str(tmp_path))
    assert all(os.path.exists(f) for f in files)
    assert "series fig20" in note and "3 of 8 analysed band modes" in note
    drawn = [int(m) for m in re.findall(r"(\d+) \(first new contact", note)]
    assert len(drawn) == 4 and {11, 14, 16} <= set(drawn)
    # without the series: the main series, its lowest modes
    files, note = study_figures.fig20(study.Results("x.h5", {}, recs[:1]), str(tmp_path))
    assert "series main" in note and "0 of 3" in note


def test_a_packing_whose_analysis_fails_is_left_out_and_the_task_kept(monkeypatch):
    """The onset packing's zero-mode count can have no clear gap (2D N = 240, alpha = 1.002,
    seed 16: ratio 5.5e5 against 1e6): that packing is left out, said so, and the ladder's
    packings stay (the whole task was lost before)."""
    from ellipslepc.errors import SolveError
    cfg = study_config.parse_config(BAND)
    task, = study_config.expand_tasks(cfg)
    real = study.analyse_packing

    def flaky(pk, *a, **k):
        if pk.dphi == 0:
            raise SolveError("zero modes of H: no gap (test)")
        return real(pk, *a, **k)

    monkeypatch.setattr(study, "analyse_packing", flaky)
    said = []
    groups, _, skipped, uncounted = study.run_task(task, cfg, log=said.append)
    assert skipped == [0.0] and uncounted == [0.0]
    left = f"/left_out/{task.name}/onset"
    assert sorted(groups) == sorted([f"/{task.name}/dphi{d:.3g}" for d in task.dphi] + [left])
    assert any("onset: analysis failed, left out: zero modes of H" in m for m in said)
    # the left-out onset keeps its configuration (to be analysed again), not its spectra
    ds, at = groups[left]
    assert "eigenvalues" not in ds and at["dphi"] == 0.0
    assert at["analysis_error"] == "zero modes of H: no gap (test)"


def test_a_task_with_no_packing_left_keeps_its_uncounted_packings(monkeypatch, tmp_path):
    """Every packing of a task failing at the zero-mode count fails the task ("no packing to
    keep"); its shard still says which packings those were, so the root's `uncounted` (and the
    report's N_z rate with them as misses) counts them (before, the task's only trace was
    its failure message)."""
    import h5py
    from ellipslepc.errors import SolveError
    from ellipslepc.studies.runner import NothingToKeep
    cfg = study_config.parse_config(BAND)
    task, = study_config.expand_tasks(cfg)

    def never(pk, *a, **k):
        raise SolveError("zero modes of H: no gap (test)")

    monkeypatch.setattr(study, "analyse_packing", never)
    with pytest.raises(NothingToKeep, match="no packing to keep") as e:
        study.run_task(task, cfg)
    assert e.value.uncounted == e.value.skipped == [0.0] + sorted(task.dphi)
    out = str(tmp_path / "r.h5")
    r = study.run_study(cfg, BAND, out, quiet=True)
    assert r["n_done"] == 1 and r["merged"]
    with h5py.File(out, "r") as f:
        failed, uncounted = (json.loads(f.attrs[k]) for k in ("failed", "uncounted"))
    assert [t for t, _ in failed] == [task.name]
    assert uncounted == [[task.name, d] for d in [0.0] + sorted(task.dphi)]
    # the packings themselves are kept, under /left_out, as packings (the ones the task made:
    # the same seed gives the same packings), and are not read as results
    from ellipslepc.io import read_packings
    kept = read_packings(out)
    assert sorted(kept) == sorted(e.value.left)
    assert sorted(kept) == sorted(f"/left_out/{task.name}/{'onset' if d == 0 else f'dphi{d:.3g}'}"
                                  for d in [0.0] + list(task.dphi))
    onset = kept[f"/left_out/{task.name}/onset"]
    made = e.value.left[f"/left_out/{task.name}/onset"][0]
    assert onset.position.tolist() == made["position"].tolist() and onset.dphi == 0.0
    assert onset.extra_attrs["analysis_error"] == "zero modes of H: no gap (test)"
    res = study.read_study(out)
    assert res.records == [] and res.left_out == sorted(kept)
    from ellipslepc.studies.report import nz_summary
    said = " ".join(nz_summary(res))
    assert f"configurations of {len(kept)} of them are kept" in said and "/left_out/" in said


def test_variant_inertia_scale_and_protocol_reach_jam_and_the_groups(monkeypatch):
    """variants = [{inertia_scale = 'alpha', protocol = 'regrow'}]: the task's jam integrates
    FIRE with it and follows that onset protocol, the packings carry the resolved factor and
    the protocol, and the groups say which setting made them."""
    cfg = study_config.parse_config(TINY.replace("alpha = [1.05, 2.0]", "alpha = [1.3]")
                                    + "[[series]]\nname = 'b'\nN = [16]\nalpha = [1.3]\n"
                                    "variants = [{inertia_scale = 'alpha', "
                                    "protocol = 'regrow'}]\n")
    task = [t for t in study_config.expand_tasks(cfg) if t.series == "b"][0]
    seen = {}
    real = study.jam

    def jam(*a, **kw):
        seen.update(kw)
        res = real(*a, **kw)
        seen["attr"] = res.onset.extra_attrs.get("inertia_scale")
        seen["made"] = res.onset.extra_attrs.get("protocol")
        return res
    monkeypatch.setattr(study, "jam", jam)
    groups, _, _, _ = study.run_task(task, cfg)
    assert seen["inertia_scale"] == "alpha" and seen["protocol"] == "regrow"
    assert seen["attr"] == pytest.approx(0.3)
    assert seen["made"] == "compress-decompress-regrow"
    assert {at["inertia_scale"] for _, at in groups.values()} == {"alpha"}
    assert {at["protocol"] for _, at in groups.values()} == {"regrow"}


def test_a_task_stopped_in_its_onset_search_resumes_from_its_checkpoint(tmp_path, monkeypatch):
    """A study stopped inside a task's onset search keeps the protocol state in OUT.parts
    (taskNNNNN.jam.onset.ckpt); the rerun goes on from there (its first protocol step is not
    step 0), marks the shard resumed, removes the checkpoint, and gives the packings of an
    uninterrupted study bit for bit."""
    text = TINY.replace("alpha = [1.05, 2.0]", "alpha = [1.3, 1.5]")
    cfg = _cfg(tmp_path, text)
    ref = str(tmp_path / "ref.h5")
    assert main(["study", cfg, "--out", ref, "--no-figures", "--quiet"]) == 0

    class Halt(BaseException):
        pass

    real = study.jam
    first = []

    def jam(*a, progress=None, checkpoint=None, **kw):
        def cb(k, *rest):
            if not first:
                first.append(k)
            if halt and k == 12:
                raise Halt
        return real(*a, progress=cb, checkpoint=checkpoint, checkpoint_every=0.0, **kw)

    monkeypatch.setattr(study, "jam", jam)
    out = str(tmp_path / "r.h5")
    halt = True
    with pytest.raises(Halt):
        study.run_study(study_config.parse_config(text), text, out, quiet=True)
    parts = out + ".parts"
    assert "task00000.jam.onset.ckpt" in os.listdir(parts)
    assert "task00000.h5" not in os.listdir(parts)
    halt, first[:] = False, []
    r = study.run_study(study_config.parse_config(text), text, out, quiet=True, max_tasks=1)
    assert r["n_done"] == 1 and first == [12]       # the step after the last checkpoint
    import h5py
    with h5py.File(os.path.join(parts, "task00000.h5"), "r") as f:
        assert int(f.attrs["resumed"]) == 1
    assert not [f for f in os.listdir(parts) if ".ckpt" in f]
    assert main(["study", cfg, "--out", out, "--no-figures", "--quiet"]) == 0
    a, b = study.read_study(ref), study.read_study(out)
    assert [r.group for r in a.records] == [r.group for r in b.records] and a.records
    for ra, rb in zip(a.records, b.records):
        for k in ("position", "orientation", "semi_axes", "eigenvalues"):
            assert np.array_equal(ra.data[k], rb.data[k]), (ra.group, k)
        assert ra.attrs["phi_J"] == rb.attrs["phi_J"]


def test_recheck_spectra_finds_a_stored_spectrum_that_the_configuration_does_not_give(
        band_task, tmp_path, capsys):
    """studies/runs/recheck_spectra.py (the check of kept shards after the Numba cache fault)
    remakes each stored packing's spectra: a shard as the study writes it passes, bitwise;
    one whose stored eigenvalues of M were changed by 1e-6 of the largest is reported."""
    import h5py
    sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "studies", "runs"))
    try:
        import recheck_spectra
    finally:
        sys.path.pop(0)
    task, groups = band_task
    parts = tmp_path / "parts"
    parts.mkdir()
    study.write_study_groups(str(parts / "task00000.h5"), groups, dict(complete=1))
    assert recheck_spectra.main([str(parts)]) == 0
    assert "0 differ" in capsys.readouterr().out
    with h5py.File(parts / "task00000.h5", "r+") as f:
        w = f[f"/{task.name}/onset/eigenvalues"]
        w[-1] = w[-1] * (1 + 1e-6)
    assert recheck_spectra.main([str(parts)]) == 1
    out = capsys.readouterr().out
    assert "1 differ" in out and f"/{task.name}/onset" in out.split("DIFFERS")[0]
