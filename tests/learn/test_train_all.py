"""``fusiond train all --quick``: both cells trained, exported, carded, scored beside the shipped ones."""

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    from fusiond.recording import write_session
    from fusiond.sim import simulate

    p = tmp_path_factory.mktemp("rec") / "s.mcap"
    write_session(str(p), simulate(seed=2103, duration_s=25.0))
    return p


def test_train_all_quick_fine_tunes_exports_and_compares_with_the_shipped_models(recording, tmp_path, capsys):
    from fusiond.cli import main as fusiond_main
    from fusiond.core.cells import load_cells
    from fusiond.core.fusion import FusionConfig
    from fusiond.core.recipe_check import recipe_mismatches
    from fusiond.learn import recipes
    from fusiond.learn.checkpoint import load_checkpoint

    out = tmp_path / "myrig"
    assert fusiond_main(["train", "all", "--data", str(recording), "--out", str(out), "--quick", "--no-progress",
                         "--from", str(ROOT / "models")]) == 0
    text = capsys.readouterr().out
    assert "held-out windows" in text and text.count("shipped") >= 4
    cells = load_cells(out)  # what `fusiond run --model out` loads
    assert cells.orientation.name == "orientation" and cells.position.k == 3
    for kind in ("orientation", "position"):
        meta = json.loads((out / f"{kind}.json").read_text())
        assert meta["recipe"]["window"]["dmp_lag"] == "estimate"
        assert (out / f"{kind}.md").exists()
        ck = load_checkpoint(out / f"{kind}.pt")
        assert ck.metrics["fine_tuned_from"]["name"] == kind
        # the fine-tune recipe, used and recorded (quick shortens epochs, patience and stride only)
        assert meta["recipe"]["name"] == "fine-tune"
        want = recipes.recipe(kind, quick=True, fine_tune=True)["train"]
        assert {k: meta["recipe"]["train"][k] for k in want} == want
        assert ck.train.to_dict() == meta["recipe"]["train"]
        assert [h["lr"] for h in ck.history] == [ck.train.lr_at(h["epoch"]) for h in ck.history]
    ori = load_checkpoint(out / "orientation.pt")
    assert ori.train.lr_schedule == recipes.FINE_TUNE["orientation"]["lr_schedule"] == "cosine"
    assert ori.history[-1]["lr"] < ori.train.lr  # the cosine schedule ran, not the shipped constant rate
    assert ori.train.batch == recipes.FINE_TUNE["orientation"]["batch"] != recipes.BATCH
    # the orientation fine-tune refits the normalisation and rehearses the shipped cells' own data; the sidecar
    # says which data (recipes.REHEARSAL), the position one has none
    assert ori.train.init_stats == "refit" and ori.train.rehearsal == recipes.FINE_TUNE["orientation"]["rehearsal"] > 0
    reh = json.loads((out / "orientation.json").read_text())["recipe"]["rehearsal"]
    assert reh["seeds"] == list(recipes.REHEARSAL["seeds"]) and reh["windows"] > 0 and reh["split"] == "train"
    assert "rehearsal" not in json.loads((out / "position.json").read_text())["recipe"]
    assert "rehearsal 0.5 x" in (out / "orientation.md").read_text()
    assert ori.train.augment == "mirror" == json.loads((out / "orientation.json").read_text())["recipe"]["train"]["augment"]
    assert "mirrored afresh each epoch" in (out / "orientation.md").read_text()
    assert json.loads((out / "position.json").read_text())["recipe"]["window"]["pos_spline"] == "kalman"
    assert json.loads((out / "comparison.json").read_text())["recipe"] == "fine-tune"
    cmp = json.loads((out / "comparison.json").read_text())["results"]
    for kind in ("orientation", "position"):
        assert cmp[kind]["shipped"]["windows"] == cmp[kind]["new"]["windows"] > 0  # the same held-out windows
    assert recipe_mismatches(out, FusionConfig(estimator="cascade")) == []


def test_train_all_wants_a_directory(recording, tmp_path, capsys):
    from fusiond.cli import main as fusiond_main

    assert fusiond_main(["train", "all", "--data", str(recording), "--out", str(tmp_path / "m.pt"), "--quick"]) == 2
    assert "model directory" in capsys.readouterr().out


def test_train_all_seed_is_the_training_seed_recorded_in_the_sidecars(recording, tmp_path):
    """``--seed N``: both cells' TrainConfig.seed, in the sidecars and the cards; another seed, other weights."""
    import torch
    from fusiond.cli import main as fusiond_main
    from fusiond.learn import recipes
    from fusiond.learn.checkpoint import load_checkpoint

    outs = {}
    for seed in (None, 1):
        out = outs[seed] = tmp_path / f"m{seed}"
        argv = ["train", "all", "--data", str(recording), "--out", str(out), "--quick", "--no-progress"]
        assert fusiond_main(argv + (["--seed", str(seed)] if seed is not None else [])) == 0
    for kind in ("orientation", "position"):
        for seed, want in ((None, recipes.SEED), (1, 1)):
            meta = json.loads((outs[seed] / f"{kind}.json").read_text())
            assert meta["recipe"]["train"]["seed"] == want == load_checkpoint(outs[seed] / f"{kind}.pt").train.seed
            assert f"seed {want}," in (outs[seed] / f"{kind}.md").read_text()
            assert json.loads((outs[seed] / "comparison.json").read_text())["seed"] == want
        a = load_checkpoint(outs[None] / f"{kind}.pt").state_dict
        b = load_checkpoint(outs[1] / f"{kind}.pt").state_dict
        assert a.keys() == b.keys()
        assert any(not torch.equal(a[k], b[k]) for k in a)  # the seed reached the training
