"""``mqvae export RUN DEST``: a finished run folder's report inputs without its datasets and models.

The exported folder regenerates the report (the same Claims table), lists every left-out file in
``EXPORT.json`` with the size and sha256 its stage recorded, refuses any other stage in one line,
and still detects an altered file. Works on copies of the finished tiny run of
tests/test_run_folders.py (its session fixture ``finished_run``)."""

import json
import shutil
from pathlib import Path

import pytest

from mqvae_jax.experiment import cli
from mqvae_jax.experiment import errors as E
from mqvae_jax.experiment import export as X
from mqvae_jax.experiment import pipeline as P
from test_run_folders import _err, _flip_byte, _tree_state, build_finished_run


def _claims(report: Path) -> list[str]:
    """The rows of the report's Claims table."""
    text = report.read_text().split("## Claims", 1)[1].split("\n## ", 1)[0]
    return [line for line in text.splitlines() if line.startswith("|")]


@pytest.fixture(scope="session")
def finished_run(tmp_path_factory):
    return build_finished_run(tmp_path_factory)  # the run tests/test_run_folders.py uses, made once


@pytest.fixture(scope="module")
def exported(finished_run, tmp_path_factory):
    dest = tmp_path_factory.mktemp("export") / "DEST"
    assert cli.main(["export", str(finished_run), str(dest), "--no-progress"]) == 0
    return dest


def test_an_export_keeps_the_report_inputs_and_lists_what_it_left_out(finished_run, exported):
    record = json.loads((exported / "EXPORT.json").read_text())
    assert record["source"] == str(finished_run)
    left = record["left_out"]
    for s in P.STAGES:
        outputs = json.loads((finished_run / s / "stage.json").read_text())["outputs"]
        assert (exported / s / "stage.json").read_bytes() == (finished_run / s / "stage.json").read_bytes()
        for rel, info in outputs.items():
            if (exported / s / rel).is_file():  # kept: the same bytes
                assert f"{s}/{rel}" not in left and (exported / s / rel).read_bytes() == (
                    finished_run / s / rel).read_bytes()
            else:  # left out: listed with its recorded size and sha256
                assert left[f"{s}/{rel}"] == {"stage": s, **info}
    heavy = {p.relative_to(exported).as_posix() for p in exported.rglob("*")
             if p.name in ("train.npz", "latents.npz", "world_model.npz", "history.json") or p.name.startswith(
                 ("vae_seed_", "events.out")) or p.name in ("checkpoints", "median", "tensorboard")}
    assert heavy == set()
    assert "collect/dataset/meta.json" in left  # the report reads collect's record, not its dataset
    for kept in ("train-vae/qvae/summary.json", "train-vae/qvae/config.json",
                 "train-vae/qvae/metrics.jsonl", "analyze/qvae/analysis.json", "analyze/minimal.json",
                 "analyze/qvae/recon.npz", "train-world/qvae_masked/summary.json",
                 "train-world/qvae_masked/test_eval.npz", "evaluate/summary.json",
                 "evaluate/qvae_masked/episodes.json", "evaluate/qvae_masked/combo_summary.json",
                 "report/report.md", "config.json"):
        assert (exported / kept).is_file(), kept
    size = sum(p.stat().st_size for p in exported.rglob("*") if p.is_file())
    assert size < sum(v["size"] for v in left.values()) / 5


def test_the_exported_folder_regenerates_the_report_and_refuses_every_other_stage(finished_run, exported, tmp_path,
                                                                                  capsys):
    dest = tmp_path / "DEST"
    shutil.copytree(exported, dest)
    (dest / "report" / "report.md").unlink()  # what follows reads nothing of the old report
    assert P.report_main(["--out", str(dest), "--no-progress", "--force"]) == 0
    assert _claims(dest / "report" / "report.md") == _claims(finished_run / "report" / "report.md")
    assert (json.loads((dest / "report" / "summary.json").read_text())
            == json.loads((finished_run / "report" / "summary.json").read_text()))
    assert P.stage_status(dest, P.resolve_config(None, None, [], str(dest))[0], "report")[0] == "done"
    capsys.readouterr()
    before = _tree_state(dest)
    for main, needs in ((P.train_world_main, "analyze/beta_vae/latents.npz"),
                        (P.collect_main, "collect/dataset/test.npz"),
                        (P.evaluate_main, "train-world/beta_vae_masked/seed1/world_model.npz")):
        assert main(["--out", str(dest), "--no-progress"]) == E.EXIT_CODES["stage"]
        assert _err(capsys).endswith(f"error: {dest} is an exported run folder without {needs}; rerun from the full "
                                     f"run ({finished_run}; EXPORT.json lists what was left out)")
    assert _tree_state(dest) == before


def test_a_flipped_byte_in_an_exported_file_is_detected(exported, tmp_path, capsys):
    dest = tmp_path / "DEST"
    shutil.copytree(exported, dest)
    _flip_byte(dest / "train-world" / "qvae_masked" / "test_eval.npz")
    before = _tree_state(dest)
    assert P.report_main(["--out", str(dest), "--no-progress", "--force"]) == E.EXIT_CODES["stage"]
    line = _err(capsys)
    assert line.startswith(f"mqvae report: error: stage 'report' needs stage 'train-world' of {dest} up to date: "
                           f"{dest / 'train-world' / 'qvae_masked' / 'test_eval.npz'} changed content (sha256); the "
                           "export cannot be repaired: export the full run")
    assert _tree_state(dest) == before and not (dest / ".report.partial").exists()


def test_export_refuses_an_unfinished_run_an_export_and_a_used_destination(finished_run, exported, tmp_path,
                                                                           capsys):
    run = tmp_path / "RUN"
    shutil.copytree(finished_run, run)
    _flip_byte(run / "evaluate" / "qvae_masked" / "episodes.json")
    assert X.export_main([str(run), str(tmp_path / "D1"), "--no-progress"]) == E.EXIT_CODES["stage"]
    assert _err(capsys) == (
        f"mqvae export: error: {run}: stage 'evaluate' is not complete ({run / 'evaluate' / 'qvae_masked'}"
        f"/episodes.json changed content (sha256)); finish the run (`mqvae run stretch-reach --preset tiny --out "
        f"{run} --stages evaluate`) before exporting it")
    assert X.export_main([str(exported), str(tmp_path / "D2"), "--no-progress"]) == E.EXIT_CODES["stage"]
    assert _err(capsys) == (f"mqvae export: error: {exported} is an exported run folder itself; export from the full "
                            f"run ({finished_run})")
    (tmp_path / "D3").mkdir()
    (tmp_path / "D3" / "notes.txt").write_text("mine")
    assert X.export_main([str(finished_run), str(tmp_path / "D3"), "--no-progress"]) == E.EXIT_CODES["config"]
    assert _err(capsys) == (f"mqvae export: error: DEST: {tmp_path / 'D3'} exists and is not an empty folder; "
                            "export into a new folder")
    assert not (tmp_path / "D1").exists() and not (tmp_path / "D2").exists()
    assert [p.name for p in (tmp_path / "D3").iterdir()] == ["notes.txt"]
    assert not [p for p in tmp_path.iterdir() if ".export-" in p.name]  # no half-built export left


COMMITTED = sorted(p.parent for p in (Path(__file__).resolve().parents[1] / "docs" / "results").glob("*/EXPORT.json"))


@pytest.mark.parametrize("run", COMMITTED, ids=[p.name for p in COMMITTED])
def test_every_committed_run_folder_regenerates_the_report_it_holds(run, tmp_path):
    """The committed report is what the code says of the committed records: regenerated from a copy
    (the claims, their intervals and verdicts), it equals the one in the folder."""
    dest = tmp_path / run.name
    shutil.copytree(run, dest)
    assert P.report_main(["--out", str(dest), "--no-progress", "--force"]) == 0
    got = json.loads((dest / "report" / "summary.json").read_text())
    want = json.loads((run / "report" / "summary.json").read_text())
    assert got["claims"] == want["claims"], f"{run.name}: regenerate with `mqvae report --out {run} --force`"
    assert _claims(dest / "report" / "report.md") == _claims(run / "report" / "report.md")
