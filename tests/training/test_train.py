"""Training as a whole: overfitting one branch, exact resume, refused checkpoints, gradients of every term, DDP."""

from __future__ import annotations

import csv
import math
import os
import socket
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from training.config import load_config  # noqa: E402
from training.data import BranchDataset, collate  # noqa: E402
from training.losses import chamfer_l1  # noqa: E402
from training.train import CheckpointError, build_run, generator_losses, main, train, train_step  # noqa: E402


def tiny(variant: str = "joint-gsv", **train_settings):
    config = load_config("tiny", variant)
    return replace(config, train=replace(config.train, **train_settings)) if train_settings else config


def stage_two_outputs(config, data):
    """A stage-2 run of config, a batch of the first two training samples, and its training-mode outputs."""
    run = build_run(config, 2, torch.device("cpu"))
    dataset = BranchDataset(data, "train", config.model.input_points, augment=False, seed=0)
    batch = collate([dataset[0], dataset[1]])
    run.model.train()
    return run, batch, run.model(batch["partial"], batch["complete"])


def test_tiny_model_overfits_one_branch_on_cpu(branch_dataset):
    torch.manual_seed(0)
    config = tiny("adapointr", lr=3e-3)
    run = build_run(config, 1, torch.device("cpu"))
    dataset = BranchDataset(branch_dataset, "train", config.model.input_points, augment=False, seed=0)
    batch = collate([dataset[0]])
    with torch.no_grad():
        run.model.eval()
        before = float(chamfer_l1(run.model(batch["partial"])["dense"], batch["complete"]))
    for _ in range(150):
        train_step(run, batch, epoch=0)
    with torch.no_grad():
        run.model.eval()
        after = float(chamfer_l1(run.model(batch["partial"])["dense"], batch["complete"]))
    assert after < before / 5, f"CD-l1 {before:.4f} -> {after:.4f}"


def test_every_loss_term_gives_the_completion_network_a_gradient(branch_dataset):
    torch.manual_seed(1)
    config = tiny("joint-gsv")
    config = replace(config, loss=replace(config.loss, surface=1.0, balance=1.0, interior=1.0, skeleton_radius=1.0))
    run, batch, outputs = stage_two_outputs(config, branch_dataset)
    terms = generator_losses(outputs, batch, run, epoch=0)
    assert {"cd_coarse", "cd_dense", "denoise", "repulsion", "skeleton", "gan", "variance", "surface",
            "balance", "interior", "skeleton_radius"} <= set(terms)
    parameters = [p for p in run.model.parameters() if p.requires_grad]
    for name, term in terms.items():
        if name == "total":
            continue
        grads = torch.autograd.grad(term, parameters, retain_graph=True, allow_unused=True)
        norm = sum(float(g.abs().sum()) for g in grads if g is not None)
        assert norm > 0, f"{name} gives the completion network no gradient"


def test_variance_near_only_replaces_the_variance_term_in_training(branch_dataset):
    from training import losses

    torch.manual_seed(2)
    config = tiny("joint-gsv")
    near_only = replace(config, loss=replace(config.loss, variance_near_only=True))
    run, batch, outputs = stage_two_outputs(near_only, branch_dataset)
    term = generator_losses(outputs, batch, run, epoch=0)["variance"]
    w = near_only.loss
    expected = w.variance * sum(losses.variance_loss(outputs[k], batch["skeleton"], batch["skeleton_radii"],
                                                     w.surface_reach) for k in ("coarse", "dense"))
    assert term.item() == pytest.approx(expected.item(), rel=1e-6)
    run.config = config  # the paper's form on the same outputs is a different number
    assert generator_losses(outputs, batch, run, epoch=0)["variance"].item() != pytest.approx(term.item(), rel=1e-3)
    grads = torch.autograd.grad(term, [p for p in run.model.parameters() if p.requires_grad], allow_unused=True)
    assert sum(float(g.abs().sum()) for g in grads if g is not None) > 0


def test_stage_two_skeleton_term_supervises_the_radii(branch_dataset):
    from training import losses

    torch.manual_seed(3)
    config = tiny("joint-gsv")
    run, batch, outputs = stage_two_outputs(config, branch_dataset)
    term = generator_losses(outputs, batch, run, epoch=0)["skeleton"]
    centres_only = config.loss.skeleton * losses.skeleton_cd_loss(outputs["skeleton"], batch["skeleton"])
    with_radii = config.loss.skeleton * losses.skeleton_cd_loss(outputs["skeleton"], batch["skeleton"],
                                                                 outputs["skeleton_radii"], batch["skeleton_radii"])
    assert term.item() == pytest.approx(with_radii.item(), rel=1e-6)
    assert term.item() > centres_only.item() * (1 + 1e-3)
    (radius_gradient,) = torch.autograd.grad(term, outputs["skeleton_radii"], retain_graph=True)
    assert float(radius_gradient.abs().sum()) > 0
    run.config = replace(config, loss=replace(config.loss, skeleton_radii=False))
    assert generator_losses(outputs, batch, run, epoch=0)["skeleton"].item() == pytest.approx(centres_only.item(), rel=1e-6)
    run.config = replace(config, loss=replace(config.loss, skeleton_radius=2.0))
    own = generator_losses(outputs, batch, run, epoch=0)["skeleton_radius"]
    radius_only = losses.skeleton_radius_loss(outputs["skeleton"], batch["skeleton"], outputs["skeleton_radii"],
                                              batch["skeleton_radii"])
    assert own.item() == pytest.approx(2.0 * radius_only.item(), rel=1e-6) and own.item() > 0
    run.config = replace(config, loss=replace(config.loss, skeleton_radius=2.0, skeleton_radius_junction_weight=4.0,
                                              skeleton_radius_junction_reach_m=0.1))
    weighted = generator_losses(outputs, batch, run, epoch=0)["skeleton_radius"]
    weights = losses.junction_weights(batch["skeleton"], batch["scale"], 0.1, 4.0)
    assert 1.0 in weights and 5.0 in weights  # the tiny sample's axis runs past 0.1 m
    assert weighted.item() == pytest.approx(2.0 * losses.skeleton_radius_loss(
        outputs["skeleton"], batch["skeleton"], outputs["skeleton_radii"], batch["skeleton_radii"], weights).item(),
        rel=1e-6)


def test_with_the_radius_head_the_skeleton_term_trains_the_published_radius_and_its_own_term_the_head(
        branch_dataset):
    torch.manual_seed(4)
    config = tiny("joint-gsv")
    config = replace(config, model=replace(config.model, skeleton_radius_head=True),
                     loss=replace(config.loss, skeleton_radius=1.0))
    run, batch, outputs = stage_two_outputs(config, branch_dataset)
    head = run.model.skeleton_head
    # A fresh head is the published radius; give it a correction, as after some training.
    torch.testing.assert_close(outputs["skeleton_base_radii"], outputs["skeleton_radii"])
    with torch.no_grad():
        head.radius_scale[-1].weight.normal_(0.0, 0.1)
    outputs = run.model.train()(batch["partial"], batch["complete"])
    terms = generator_losses(outputs, batch, run, epoch=0)

    def reaches(term, module):
        grads = torch.autograd.grad(term, list(module.parameters()), retain_graph=True, allow_unused=True)
        return any(g is not None and g.abs().sum() > 0 for g in grads)

    assert reaches(terms["skeleton"], head.net) and not reaches(terms["skeleton"], head.radius_scale)
    assert reaches(terms["skeleton_radius"], head.radius_scale) and not reaches(terms["skeleton_radius"], head.net)


def test_where_every_centre_has_a_scan_circle_only_the_head_everywhere_setting_trains_the_head(branch_dataset,
                                                                                               monkeypatch):
    from training import model as model_module
    from training.config import ConfigError, config_from_dict

    with pytest.raises(ConfigError, match=r"bad\.toml: \[loss\] skeleton_radius_head_everywhere needs \[model\] "
                                          r"skeleton_scan_circle"):
        config_from_dict({"loss": {"skeleton_radius_head_everywhere": True}}, "bad.toml")

    def a_circle_everywhere(centres, scan, *window, **options):
        """Every centre unmoved, with a circle of radius 0.05 from the first reach."""
        shape = centres.shape[:2]
        return torch.zeros_like(centres), torch.full(shape, 0.05), torch.ones(shape, dtype=torch.int64)

    monkeypatch.setattr(model_module, "onto_scan_circle", a_circle_everywhere)
    torch.manual_seed(4)
    config = tiny("joint-gsv")
    config = replace(config, model=replace(config.model, skeleton_radius_head=True, skeleton_scan_circle=True),
                     loss=replace(config.loss, skeleton_radius=1.0))
    head_trained = {}
    for everywhere in (False, True):
        run, batch, _ = stage_two_outputs(replace(config, loss=replace(config.loss,
                                                                       skeleton_radius_head_everywhere=everywhere)),
                                          branch_dataset)
        head = run.model.skeleton_head
        with torch.no_grad():  # a head that has begun to learn, so the gradient reaches its first layers
            head.radius_scale[-1].weight.normal_(0.0, 0.1)
        outputs = run.model.train()(batch["partial"], batch["complete"])
        assert (outputs["skeleton_radii"] == 0.05).all()  # the circles' radii, not the head's
        assert (outputs["skeleton_head_radii"] != 0.05).all()
        term = generator_losses(outputs, batch, run, epoch=0)["skeleton_radius"]
        grads = torch.autograd.grad(term, list(head.radius_scale.parameters()), allow_unused=True)
        head_trained[everywhere] = any(g is not None and g.abs().sum() > 0 for g in grads)
    assert head_trained == {False: False, True: True}


def test_the_radius_head_learns_a_samples_radii_from_a_base_far_too_thick(branch_dataset):
    from training import losses

    torch.manual_seed(0)
    config = tiny("joint-gsv")
    config = replace(config, model=replace(config.model, skeleton_radius_head=True))
    run, batch, _ = stage_two_outputs(config, branch_dataset)
    optimizer = torch.optim.Adam(run.model.parameters(), lr=5e-4)
    history = []
    for _ in range(50):
        out = run.model(batch["partial"], batch["complete"])
        loss = losses.skeleton_radius_loss(out["skeleton"], batch["skeleton"], out["skeleton_radii"],
                                           batch["skeleton_radii"])
        base = losses.skeleton_radius_loss(out["skeleton"], batch["skeleton"], out["skeleton_base_radii"],
                                           batch["skeleton_radii"])
        history.append((loss.item(), base.item()))
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    (first, first_base), (last, last_base) = history[0], history[-1]
    assert first == pytest.approx(first_base)  # the head starts as the published radius
    # An untrained base is off by more than three true radii (the loss sums both directions), and nothing
    # here trains it; the head still learns.
    assert first / 2 > 3 * batch["skeleton_radii"].mean() and last_base > first / 2
    assert last < first / 10, history[::10]


def test_the_push_out_of_the_tube_waits_for_its_epoch_in_training_not_in_validation(branch_dataset, monkeypatch):
    from torch.utils.data import DataLoader

    from training import ops
    from training.train import validate

    pushes = []
    push = ops.push_out_of_tube
    monkeypatch.setattr(ops, "push_out_of_tube", lambda *args: pushes.append(1) or push(*args))
    config = tiny("joint-gsv", dense_outside_skeleton_from_epoch=2)
    config = replace(config, model=replace(config.model, dense_outside_skeleton=True))
    run = build_run(config, 2, torch.device("cpu"))
    dataset = BranchDataset(branch_dataset, "train", config.model.input_points, augment=False, seed=0)
    batch = collate([dataset[0], dataset[1]])
    counts = []
    for epoch in (0, 1, 2, 3):
        train_step(run, batch, epoch)
        counts.append(len(pushes))
    assert counts == [0, 0, 1, 2]
    validate(run, DataLoader(dataset, batch_size=2, collate_fn=collate))
    assert len(pushes) == 2 + (len(dataset) + 1) // 2  # validation measures the model as inference runs it


def test_a_push_epoch_without_the_push_is_refused_by_name():
    from training.config import ConfigError, config_from_dict

    document = {"model": {}, "train": {"dense_outside_skeleton_from_epoch": 5}}
    with pytest.raises(ConfigError, match=r"bad.toml: \[train\] dense_outside_skeleton_from_epoch needs \[model\] "
                                          "dense_outside_skeleton = true"):
        config_from_dict(document, "bad.toml")
    document["model"]["dense_outside_skeleton"] = True
    assert config_from_dict(document, "good.toml").train.dense_outside_skeleton_from_epoch == 5


def test_the_training_loader_thins_as_the_config_says_and_validation_never(branch_dataset):
    from training.train import make_loaders

    train_set, _, val_loader = make_loaders(branch_dataset, tiny(thin_fraction=1.0, thin_voxel_m=(0.01, 0.01)),
                                            world=1, rank=0)
    plain_set, *_ = make_loaders(branch_dataset, tiny(), world=1, rank=0)
    thinned, plain = train_set[0]["partial"], plain_set[0]["partial"]
    assert len(torch.unique(thinned, dim=0)) < len(torch.unique(plain, dim=0))
    assert not val_loader.dataset.augment  # so never thinned


def test_circles_on_the_scan_need_the_circles_and_reach_the_model_in_training_and_validation(branch_dataset,
                                                                                            monkeypatch, tmp_path):
    from training.config import ConfigError, config_from_dict
    from training.model import BranchCompletionModel

    with pytest.raises(ConfigError, match=r"bad.toml: \[train\] circles_on_scan needs \[model\] skeleton_scan_circle"):
        config_from_dict({"train": {"circles_on_scan": True}}, "bad.toml")
    config = tiny()
    config = replace(config, model=replace(config.model, skeleton_radius_head=True, skeleton_scan_circle=True),
                     train=replace(config.train, circles_on_scan=True))
    seen = []
    forward = BranchCompletionModel.forward

    def spy(self, partial, *args, scan=None, **kwargs):
        seen.append(None if scan is None else tuple(scan.shape))
        return forward(self, partial, *args, scan=scan, **kwargs)

    monkeypatch.setattr(BranchCompletionModel, "forward", spy)
    train(config, branch_dataset, tmp_path / "run", stage=2, epochs=1, progress=False)
    assert seen and all(shape is not None and shape[1] != config.model.input_points for shape in seen)


def test_no_adversarial_weight_builds_and_trains_no_discriminator(branch_dataset, tmp_path):
    config = tiny("joint-gsv")
    config = replace(config, loss=replace(config.loss, gan=0.0))
    run = build_run(config, 2, torch.device("cpu"))
    assert run.discriminator is None and run.discriminator_optimizer is None
    dataset = BranchDataset(branch_dataset, "train", config.model.input_points, augment=False, seed=0)
    logged = train_step(run, collate([dataset[0], dataset[1]]), epoch=0)
    assert "gan" not in logged and "discriminator" not in logged and logged["variance"] > 0
    trained = train(config, branch_dataset, tmp_path / "run", stage=2, epochs=1, progress=False)
    assert trained.discriminator is None
    assert "discriminator" not in torch.load(tmp_path / "run" / "last.pt", weights_only=True)


def test_resume_continues_exactly_where_it_stopped(branch_dataset, tmp_path):
    config = tiny("joint-gs")
    straight = train(config, branch_dataset, tmp_path / "straight", epochs=2, progress=False)
    train(config, branch_dataset, tmp_path / "split", epochs=1, progress=False)
    resumed = train(config, branch_dataset, tmp_path / "split", resume_run=True, epochs=2, progress=False)
    for (name, a), (_, b) in zip(straight.model.state_dict().items(), resumed.model.state_dict().items()):
        assert torch.equal(a, b), f"{name} differs after resume"
    rows = list(csv.DictReader(open(tmp_path / "split" / "log.csv")))
    assert [r["epoch"] for r in rows] == ["0", "1"]
    assert (tmp_path / "split" / "best.pt").exists()


def test_validation_logs_evaluates_junction_figures_and_picks_best_pt_by_the_chamfer(branch_dataset, tmp_path):
    from torch.utils.data import DataLoader

    from training.evaluate import _batch_records
    from training.train import read_checkpoint, validate

    config = tiny("joint-gsv")
    run = build_run(config, 2, torch.device("cpu"))
    dataset = BranchDataset(branch_dataset, "train", config.model.input_points, augment=False, seed=0)
    dataset.fixed_view = 0
    validation = validate(run, DataLoader(dataset, batch_size=2, collate_fn=collate))
    with torch.no_grad():
        records = _batch_records(run.model, collate([dataset[0], dataset[1]]), 0, with_skeleton=True)
    for name in ("surface_junction_offset_mm", "skeleton_radius_junction_mae_mm", "skeleton_junction_axis_offset_mm",
                 "skeleton_junction_axis_recall"):
        measured = [r[name] for r in records if r[name] is not None]  # an untrained model may miss the junction
        assert measured and validation[name] == pytest.approx(np.mean(measured), rel=1e-4), name
    assert validation["cd_l1_x1000"] > 0

    train(config, branch_dataset, tmp_path / "run", epochs=3, progress=False)
    rows = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert all(float(r["val_surface_junction_offset_mm"]) > 0 for r in rows)
    assert "val_skeleton_radius_junction_mae_mm" in rows[0]  # empty where no skeleton point matches there
    chamfers = [float(r["val_cd_l1_x1000"]) for r in rows]
    best = read_checkpoint(tmp_path / "run" / "best.pt")
    assert best["best_val"] == pytest.approx(min(chamfers), rel=1e-5)
    assert best["epoch"] == 1 + chamfers.index(min(chamfers))


def test_resume_refuses_a_changed_config_and_names_the_keys(branch_dataset, tmp_path, capsys):
    """--resume keeps the run's own settings, so a different --config is an error, not silently ignored."""
    from training.config import resolve_config_path

    out = tmp_path / "run"
    common = ["--data", str(branch_dataset), "--out", str(out), "--no-progress"]
    assert main(["--config", "tiny", "--epochs", "1", *common]) == 0
    changed = tmp_path / "tiny_lr.toml"
    changed.write_text(resolve_config_path("tiny").read_text().replace("lr = 1e-3", "lr = 2e-3"))
    before = (out / "last.pt").read_bytes()
    assert main(["--config", str(changed), "--resume", "--epochs", "2", *common]) == 1
    error = capsys.readouterr().err
    assert "last.pt" in error and "train.lr: run 0.001, given 0.002" in error and "--init" in error
    assert (out / "last.pt").read_bytes() == before
    assert main(["--config", "tiny", "--resume", "--epochs", "2", *common]) == 0
    assert [r["epoch"] for r in csv.DictReader(open(out / "log.csv"))] == ["0", "1"]


def test_a_checkpoint_older_than_skeleton_radii_resumes_without_them(branch_dataset, tmp_path, capsys):
    """A run saved before the key existed trained the centres only: resuming it as today's default is refused."""
    from training.config import resolve_config_path

    out = tmp_path / "run"
    common = ["--data", str(branch_dataset), "--out", str(out), "--no-progress", "--stage", "2"]
    assert main(["--config", "tiny", "--epochs", "1", *common]) == 0
    state = torch.load(out / "last.pt", weights_only=True)
    del state["config"]["loss"]["skeleton_radii"]
    torch.save(state, out / "last.pt")
    assert main(["--config", "tiny", "--resume", "--epochs", "2", *common]) == 1
    assert "loss.skeleton_radii: run False, given True" in capsys.readouterr().err
    older = tmp_path / "tiny_old.toml"
    older.write_text(resolve_config_path("tiny").read_text().replace("[loss]", "[loss]\nskeleton_radii = false"))
    assert main(["--config", str(older), "--resume", "--epochs", "2", *common]) == 0


def test_init_starts_a_new_run_from_the_saved_completion_and_discriminator(branch_dataset, tmp_path):
    config = tiny("joint-gsv")
    train(config, branch_dataset, tmp_path / "first", stage=2, epochs=1, progress=False)
    saved = torch.load(tmp_path / "first" / "last.pt", weights_only=True)
    run = train(config, branch_dataset, tmp_path / "second", stage=2, init=tmp_path / "first" / "last.pt", epochs=0,
                progress=False)
    assert run.epoch == 0 and not run.optimizer.state  # a new run: optimisers and schedule start afresh
    for module, key in ((run.model, "model"), (run.discriminator, "discriminator")):
        for name, value in module.state_dict().items():
            torch.testing.assert_close(value, saved[key][name])
    del saved["discriminator"]
    torch.save(saved, tmp_path / "no_discriminator.pt")
    fresh = train(config, branch_dataset, tmp_path / "third", stage=2, init=tmp_path / "no_discriminator.pt",
                  epochs=0, progress=False).discriminator.state_dict()
    assert any(not torch.equal(fresh[k], run.discriminator.state_dict()[k]) for k in fresh)


def test_the_adversarial_term_waits_for_its_epoch_and_the_log_has_every_term(branch_dataset, tmp_path):
    config = tiny("joint-gsv")
    config = replace(config, loss=replace(config.loss, gan_from_epoch=1, gan_points=256))
    out = tmp_path / "run"
    (out).mkdir()
    (out / "log.csv").write_text("epoch,stage,lr,train_total,train_cd_dense,val_cd_l1_x1000,seconds\n")  # an older log
    train(config, branch_dataset, out, stage=2, epochs=2, progress=False)
    rows = list(csv.DictReader(open(out / "log.csv")))
    assert [r["epoch"] for r in rows] == ["0", "1"]
    assert rows[0]["train_gan"] == "" and float(rows[1]["train_gan"]) > 0
    for row in rows:
        for term in ("cd_coarse", "denoise", "repulsion", "skeleton", "variance", "discriminator"):
            # Repulsion is 0 while no two dense points are closer than its radius.
            assert 0 <= float(row[f"train_{term}"]) < float("inf"), term
    for term in ("surface", "balance", "interior", "skeleton_radius"):
        assert rows[1][f"train_{term}"] == "", term  # off unless its weight is set
    logged = sum(float(v) for k, v in rows[1].items() if k.startswith("train_") and v != ""
                 and k not in ("train_total", "train_discriminator"))
    assert logged == pytest.approx(float(rows[1]["train_total"]), rel=1e-4)


def test_a_checkpoint_of_another_model_is_refused_with_its_keys(branch_dataset, tmp_path, capsys):
    train(tiny("adapointr"), branch_dataset, tmp_path / "a", epochs=1, progress=False)
    with pytest.raises(CheckpointError, match="missing .*skeleton"):
        train(tiny("joint-gsv"), branch_dataset, tmp_path / "b", init=tmp_path / "a" / "last.pt", epochs=1,
              progress=False)
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    status = main(["--config", "tiny", "--data", str(branch_dataset), "--out", str(tmp_path / "c"),
                   "--init", str(tmp_path / "junk.pt"), "--epochs", "1", "--no-progress"])
    assert status == 1 and "junk.pt" in capsys.readouterr().err


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def full_loss_clouds(config):
    """The config with the loss on whole clouds: subsets are drawn per rank, so they differ with the world size."""
    return replace(config, loss=replace(config.loss, cd_points=0, repulsion_points=0))


def _ddp_worker(rank: int, world: int, port: int, data: str, out: str) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank),
                      LOCAL_RANK=str(rank))
    torch.set_num_threads(1)
    try:
        train(full_loss_clouds(tiny("adapointr", batch_size=2)), Path(data), Path(out), epochs=3, progress=False,
              device_type="cpu")  # gloo, on a machine with a GPU too
    finally:
        torch.distributed.destroy_process_group()


def test_two_gloo_processes_follow_one_process_with_the_combined_batch(branch_dataset, tmp_path):
    import torch.multiprocessing as mp

    single = train(full_loss_clouds(tiny("adapointr", batch_size=2)), branch_dataset, tmp_path / "one", epochs=3,
                   progress=False, device_type="cpu")
    assert single.epoch == 3
    mp.spawn(_ddp_worker, args=(2, _free_port(), str(branch_dataset), str(tmp_path / "two")), nprocs=2, join=True)
    one = [float(r["train_total"]) for r in csv.DictReader(open(tmp_path / "one" / "log.csv"))]
    two = [float(r["train_total"]) for r in csv.DictReader(open(tmp_path / "two" / "log.csv"))]
    assert len(one) == len(two) == 3
    # Same samples per step, gradients averaged over ranks; only the denoising jitter differs by rank
    # (measured: within 0.2 %).
    for a, b in zip(one, two):
        assert abs(a - b) <= 0.02 * a, f"one process {one}, two processes {two}"


@pytest.mark.skipif(torch.cuda.is_available(), reason="refused only where torch sees no CUDA device")
def test_cuda_asked_for_where_torch_sees_none_is_refused_before_any_work(branch_dataset, tmp_path, capsys):
    assert main(["--config", "tiny", "--data", str(branch_dataset), "--out", str(tmp_path / "run"),
                 "--device", "cuda"]) == 1
    assert "device 'cuda' asked for, but torch sees no CUDA device" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")


@needs_cuda
def test_on_cuda_a_model_reads_as_on_the_cpu():
    """The same weights on both devices: no op takes a device-specific path that changes the answer (FPS and the
    nearest-neighbour search run in numpy and a KD-tree on the CPU, in torch on CUDA)."""
    from training.model import BranchCompletionModel

    config = tiny().model
    config = replace(config, skeleton_radius_head=True, skeleton_scan_circle=True)
    torch.manual_seed(0)
    model = BranchCompletionModel(config).eval()
    generator = torch.Generator().manual_seed(1)
    partial = torch.randn(2, config.input_points, 3, generator=generator) * torch.tensor([0.05, 0.05, 0.6])
    with torch.no_grad():
        on_cpu = model(partial, scan=partial)
        on_cuda = model.cuda()(partial.cuda(), scan=partial.cuda())
    for name in ("coarse", "dense", "skeleton", "skeleton_radii"):
        assert torch.allclose(on_cuda[name].cpu(), on_cpu[name], atol=1e-4, rtol=1e-3), name


@needs_cuda
def test_on_cuda_training_runs_under_amp_and_its_checkpoint_reads_on_the_cpu(branch_dataset, tmp_path):
    run = train(tiny("joint-gsv"), branch_dataset, tmp_path / "run", stage=2, epochs=2, progress=False)
    assert run.device.type == "cuda" and run.scaler.is_enabled()
    logged = list(csv.DictReader(open(tmp_path / "run" / "log.csv")))
    assert len(logged) == 2 and all(math.isfinite(float(row["train_total"])) for row in logged)
    state = torch.load(tmp_path / "run" / "last.pt", map_location="cpu", weights_only=True)
    assert all(t.device.type == "cpu" and t.dtype != torch.float16 for t in state["model"].values())


@needs_cuda
def test_more_processes_on_a_machine_than_it_has_gpus_are_refused(branch_dataset, tmp_path, monkeypatch):
    monkeypatch.setenv("LOCAL_RANK", str(torch.cuda.device_count()))
    with pytest.raises(ValueError, match=r"needs CUDA device \d+, and torch sees \d+: start at most that many"):
        train(tiny(), branch_dataset, tmp_path / "run", epochs=1, progress=False)


def test_evaluate_reports_metres_for_every_sample_and_view(branch_dataset, tmp_path):
    import json

    from training.evaluate import main as evaluate_main

    train(tiny("joint-gsv"), branch_dataset, tmp_path / "run", epochs=1, progress=False)
    out = tmp_path / "eval.json"
    assert evaluate_main(["--checkpoint", str(tmp_path / "run" / "best.pt"), "--data", str(branch_dataset),
                          "--split", "train", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["samples"] == 2 and result["views"] == 2 and len(result["records"]) == 4
    summary = result["summary"]
    assert {"cd_l1_x1000", "cd_l2_x1000", "fscore", "surface_offset_mm", "surface_bias_mm", "partial_surface_offset_mm",
            "partial_surface_bias_mm", "surface_junction_offset_mm", "surface_junction_bias_mm", "skeleton_cd_l1_x1000",
            "skeleton_radius_mae_mm", "skeleton_radius_bias_mm", "skeleton_axis_offset_mm",
            "skeleton_junction_axis_offset_mm", "skeleton_axis_recall", "skeleton_junction_axis_recall"} <= set(summary)
    # an untrained tiny model on tubes of 30-60 cm: CD-l1 of centimetres, not of normalised units
    assert 1 < summary["cd_l1_x1000"] < 500 and 0 <= summary["fscore"] <= 1


def test_evaluate_fits_a_scan_circle_models_circles_to_each_views_own_points(branch_dataset, monkeypatch, tmp_path):
    """As the runtime does, not to the resample: the 1,500 points of each fixture view, normalised as the partial."""
    from training.evaluate import evaluate
    from training.model import BranchCompletionModel

    circles = tiny()
    circles = replace(circles, model=replace(circles.model, skeleton_radius_head=True, skeleton_scan_circle=True))
    seen = []
    forward = BranchCompletionModel.forward

    def spy(self, partial, *args, scan=None, **kwargs):
        seen.append((partial, scan))
        return forward(self, partial, *args, scan=scan, **kwargs)

    for config, name in ((circles, "circles"), (tiny(), "plain")):
        train(config, branch_dataset, tmp_path / name, stage=2, epochs=1, progress=False)
    monkeypatch.setattr(BranchCompletionModel, "forward", spy)
    assert evaluate(tmp_path / "circles" / "best.pt", branch_dataset, "train")["circles_on_scan"]
    assert len(seen) == 2  # one batch per view
    for partial, scan in seen:
        assert scan.shape == (2, 1500, 3) and partial.shape[1] == circles.model.input_points
        for one_partial, one_scan in zip(partial, scan):  # the resample's points are the scan's
            assert (one_partial[:, None] - one_scan[None]).abs().sum(-1).min(dim=1).values.max() < 1e-6
    seen.clear()
    assert not evaluate(tmp_path / "plain" / "best.pt", branch_dataset, "train")["circles_on_scan"]
    assert seen and all(scan is None for _, scan in seen)


def test_evaluate_surface_offset_is_millimetres_off_the_true_surface(branch_dataset):
    """A completion that is the true tube shrunk 20 % toward its axis reads 0.2 x its radius thin, in mm."""
    from training.evaluate import _batch_records

    dataset = BranchDataset(branch_dataset, "train", 2048, augment=False, seed=0)
    batch = collate([dataset[0], dataset[1]])
    start, end = batch["skeleton"][:, :1], batch["skeleton"][:, -1:]
    axis = (end - start) / torch.linalg.norm(end - start, dim=-1, keepdim=True)

    def toward_axis(points, fraction):
        foot = start + ((points - start) * axis).sum(-1, keepdim=True) * axis
        return foot + fraction * (points - foot)

    def model_returning(fraction):
        return lambda partial, scan=None: {"dense": toward_axis(batch["complete"], fraction)}

    exact = _batch_records(model_returning(1.0), batch, 0, with_skeleton=False)
    shrunk = _batch_records(model_returning(0.8), batch, 0, with_skeleton=False)
    for i, (a, b) in enumerate(zip(exact, shrunk)):
        # not 0: a point takes its nearest centre's radius, and the tube tapers by up to 0.03 mm in half a spacing
        assert a["cd_l1_x1000"] < 1e-3 and abs(a["surface_offset_mm"]) < 0.05 and abs(a["surface_bias_mm"]) < 0.05
        complete = batch["complete"][i] * batch["scale"][i] + batch["center"][i]
        along = ((complete - (start[i, 0] * batch["scale"][i] + batch["center"][i])) * axis[i, 0]).sum(-1)
        length = float(torch.linalg.norm(end[i, 0] - start[i, 0]) * batch["scale"][i])
        radii = np.interp(along.numpy(), np.linspace(0, length, 100), (batch["skeleton_radii"][i] * batch["scale"][i]).numpy())
        assert b["surface_bias_mm"] == pytest.approx(-200 * radii.mean(), rel=0.03)
        assert b["surface_offset_mm"] == pytest.approx(-b["surface_bias_mm"], rel=1e-5)
        assert b["surface_junction_bias_mm"] < -0.3 and abs(a["surface_junction_bias_mm"]) < 0.05
        assert a["partial_surface_offset_mm"] == b["partial_surface_offset_mm"] < 0.05  # the fixture's views lie on the tube


def test_evaluate_reads_the_junction_surface_over_the_first_reach_of_the_true_axis_only(branch_dataset):
    """Only the points whose nearest true centre lies past the reach shrunk toward the axis: the junction reads 0."""
    from training.config import JUNCTION_REACH_M
    from training.evaluate import _batch_records

    dataset = BranchDataset(branch_dataset, "train", 2048, augment=False, seed=0)
    batch = collate([dataset[0], dataset[1]])
    start, end = batch["skeleton"][:, :1], batch["skeleton"][:, -1:]
    axis = (end - start) / torch.linalg.norm(end - start, dim=-1, keepdim=True)
    complete, centres = batch["complete"].numpy(), batch["skeleton"].numpy()
    nearest = np.stack([np.argmin(((c[:, None] - k[None]) ** 2).sum(-1), axis=1) for c, k in zip(complete, centres)])
    arc_m = np.concatenate([np.zeros((2, 1)), np.cumsum(np.linalg.norm(np.diff(centres, axis=1), axis=-1), 1)], 1)
    arc_m *= batch["scale"].numpy()[:, None]
    past_reach = torch.from_numpy(np.take_along_axis(arc_m, nearest, 1) > JUNCTION_REACH_M)[..., None]
    assert past_reach.any(1).all() and not past_reach.all(1).any()
    foot = start + ((batch["complete"] - start) * axis).sum(-1, keepdim=True) * axis
    shrunk_past_reach = torch.where(past_reach, foot + 0.8 * (batch["complete"] - foot), batch["complete"])
    records = _batch_records(lambda partial, scan=None: {"dense": shrunk_past_reach}, batch, 0, with_skeleton=False)
    for record in records:
        assert abs(record["surface_junction_offset_mm"]) < 0.05 and abs(record["surface_junction_bias_mm"]) < 0.05
        assert record["surface_bias_mm"] < -0.3  # past the reach the branch reads thin


def test_evaluate_reads_radii_half_again_too_thick_as_half_the_true_radius_in_mm(branch_dataset):
    from training.evaluate import _batch_records

    dataset = BranchDataset(branch_dataset, "train", 2048, augment=False, seed=0)
    batch = collate([dataset[0], dataset[1]])
    thick = lambda partial, scan=None: {"dense": batch["complete"], "skeleton": batch["skeleton"],  # noqa: E731
                                        "skeleton_radii": 1.5 * batch["skeleton_radii"]}
    thin = lambda partial, scan=None: {**thick(partial, scan),  # noqa: E731
                                       "skeleton_radii": 0.5 * batch["skeleton_radii"]}
    true_radius_mm = 1000 * (batch["skeleton_radii"] * batch["scale"][:, None]).mean(dim=1)
    for i, (a, b) in enumerate(zip(_batch_records(thick, batch, 0, True), _batch_records(thin, batch, 0, True))):
        assert a["skeleton_radius_mae_mm"] == pytest.approx(0.5 * float(true_radius_mm[i]), rel=1e-4)
        assert a["skeleton_radius_bias_mm"] == pytest.approx(a["skeleton_radius_mae_mm"], rel=1e-6)
        assert b["skeleton_radius_bias_mm"] == pytest.approx(-a["skeleton_radius_mae_mm"], rel=1e-4)
        assert a["skeleton_cd_l1_x1000"] < 1e-3


def test_evaluate_reads_a_skeleton_moved_off_the_axis_as_that_distance_in_mm(branch_dataset):
    """True centres moved 5 mm square to the axis read 5 mm; moved only past the reach, 0 at the junction;
    centres moved past the axis's end are not counted."""
    from training import ops
    from training.config import JUNCTION_REACH_M
    from training.evaluate import _batch_records

    dataset = BranchDataset(branch_dataset, "train", 2048, augment=False, seed=0)
    batch = collate([dataset[0], dataset[1]])
    start, end = batch["skeleton"][:, :1], batch["skeleton"][:, -1:]
    axis = (end - start) / torch.linalg.norm(end - start, dim=-1, keepdim=True)
    square = torch.linalg.cross(axis, torch.tensor([0.0, 0.0, 1.0]).expand_as(axis))
    square = square / torch.linalg.norm(square, dim=-1, keepdim=True)
    five_mm = square * (0.005 / batch["scale"])[:, None, None]
    arc_m = ops.arc_length_from_first(batch["skeleton"]) * batch["scale"][:, None]
    past_reach = (arc_m > JUNCTION_REACH_M)[..., None]
    past_end = batch["skeleton"] + (end - start) * 2.0  # beyond the true axis, so counted nowhere

    def skeleton(centres):
        return lambda partial, scan=None: {"dense": batch["complete"], "skeleton": centres,
                                           "skeleton_radii": batch["skeleton_radii"]}

    layouts = {"true": batch["skeleton"], "moved": batch["skeleton"] + five_mm,
               "moved past the reach": torch.where(past_reach, batch["skeleton"] + five_mm, batch["skeleton"]),
               "half past the end": torch.cat([batch["skeleton"][:, ::2] + five_mm, past_end[:, 1::2]], dim=1)}
    records = {name: _batch_records(skeleton(centres), batch, 0, True) for name, centres in layouts.items()}
    for i in range(2):
        assert records["true"][i]["skeleton_axis_offset_mm"] < 1e-3
        assert records["true"][i]["skeleton_junction_axis_offset_mm"] < 1e-3
        for name in ("moved", "half past the end"):
            assert records[name][i]["skeleton_axis_offset_mm"] == pytest.approx(5.0, rel=1e-3)
            assert records[name][i]["skeleton_junction_axis_offset_mm"] == pytest.approx(5.0, rel=1e-3)
        assert records["moved past the reach"][i]["skeleton_junction_axis_offset_mm"] < 1e-3
        assert 0.5 < records["moved past the reach"][i]["skeleton_axis_offset_mm"] < 5.0
        assert all(records[name][i]["skeleton_axis_recall"] == 1.0 for name in ("true", "moved"))


def test_evaluate_reads_a_skeleton_bunched_on_half_the_axis_as_missing_the_rest(branch_dataset):
    """Every centre on the first half of the true axis: no offset, and a recall of the true centres within 1 cm."""
    from training.evaluate import FSCORE_THRESHOLD_M, _batch_records

    dataset = BranchDataset(branch_dataset, "train", 2048, augment=False, seed=0)
    batch = collate([dataset[0], dataset[1]])
    first_half = batch["skeleton"][:, :50]
    centres = torch.cat([first_half, first_half], dim=1)
    bunched = lambda partial, scan=None: {"dense": batch["complete"], "skeleton": centres,  # noqa: E731
                                          "skeleton_radii": batch["skeleton_radii"]}
    true_m = (batch["skeleton"] * batch["scale"][:, None, None]).double().numpy()
    for i, record in enumerate(_batch_records(bunched, batch, 0, True)):
        gaps_m = np.sqrt(((true_m[i][:, None] - true_m[i][None, :50]) ** 2).sum(-1)).min(1)
        assert record["skeleton_axis_recall"] == pytest.approx((gaps_m < FSCORE_THRESHOLD_M).mean(), abs=1e-6)
        assert 0.5 <= record["skeleton_axis_recall"] < 0.7 and record["skeleton_junction_axis_recall"] == 1.0
        assert record["skeleton_axis_offset_mm"] < 1e-3


def test_evaluate_reads_the_junction_radii_over_the_first_reach_of_the_true_axis_only(branch_dataset):
    from training.config import JUNCTION_REACH_M
    from training.evaluate import _batch_records

    dataset = BranchDataset(branch_dataset, "train", 2048, augment=False, seed=0)
    batch = collate([dataset[0], dataset[1]])
    centres_m = (batch["skeleton"] * batch["scale"][:, None, None]).numpy().astype(np.float64)
    arc_m = np.concatenate([np.zeros((2, 1)), np.cumsum(np.linalg.norm(np.diff(centres_m, axis=1), axis=-1), 1)], 1)
    near = torch.from_numpy(arc_m <= JUNCTION_REACH_M)
    assert near.any(1).all() and not near.all(1).any()  # the fixture's axes run past the reach
    far_thick = lambda partial, scan=None: {"dense": batch["complete"], "skeleton": batch["skeleton"],  # noqa: E731
                                            "skeleton_radii": torch.where(near, 1.0, 1.5) * batch["skeleton_radii"]}
    near_thin = lambda partial, scan=None: {**far_thick(partial, scan),  # noqa: E731
                                            "skeleton_radii": torch.where(near, 0.5, 1.0) * batch["skeleton_radii"]}
    radius_mm = 1000 * batch["skeleton_radii"] * batch["scale"][:, None]
    records = zip(_batch_records(far_thick, batch, 0, True), _batch_records(near_thin, batch, 0, True))
    for i, (a, b) in enumerate(records):
        assert a["skeleton_radius_junction_mae_mm"] == a["skeleton_radius_junction_bias_mm"] == 0.0
        assert a["skeleton_radius_bias_mm"] > 0
        expected_mm = -0.5 * float(radius_mm[i][near[i]].mean())
        assert b["skeleton_radius_junction_bias_mm"] == pytest.approx(expected_mm, rel=1e-4)
        assert b["skeleton_radius_junction_mae_mm"] == pytest.approx(-b["skeleton_radius_junction_bias_mm"], rel=1e-6)
