"""The training knobs of issue 32, each against an independent computation: --pos-weight (a number,
per class, auto) and --loss focal against the formulas written out in numpy, --bias-init prior and
--pos-weight auto against class priors counted on the decoded GT grids, --accumulate against N
separate backward passes summed by hand, --ncams choosing the same cameras after a resume."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from laptnet_cli.cli import main
from stage_args import stage_args
from train_by_hand import logits_of, run_start

TINY = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "16", "--decoder-width", "8"]
TINY_FLAGS = dict(model="laptnet", encoder="resnet18", encoder_width=8, channels=16, decoder_width=8,
                  precision="fp32", device="cpu", workers=0, val_split="")
COMMON = ["--precision", "fp32", "--device", "cpu", "--workers", "0", "--val-split", "", "--log-every", "0"]


def _train(inputs, out, *extra):
    main(stage_args("train", inputs, "--out", str(out), *TINY, *COMMON, *extra))


def _losses(run):
    return [json.loads(line)["loss"] for line in (run / "metrics.jsonl").read_text().splitlines()]


def _sigmoid(x):
    return 1 / (1 + np.exp(-x))


def _numpy_bce(x, t, w):
    """BCE with logits, positive weight w[c] per class, written out: mean of
    -(w t log p + (1 - t) log (1 - p)), p = sigmoid(x)."""
    p = _sigmoid(x)
    return float(np.mean(-(w[None, :, None, None] * t * np.log(p) + (1 - t) * np.log(1 - p))))


def _numpy_focal(x, t, gamma, alpha):
    """Lin et al. (2017): FL(p_t) = -alpha_t (1 - p_t)^gamma log p_t, p_t = p for t = 1 and 1 - p for
    t = 0 (a soft t mixes the two), mean over the cells; log p by logaddexp for large |x|."""
    p = _sigmoid(x)
    log_p, log_q = -np.logaddexp(0, -x), -np.logaddexp(0, x)
    pos = -alpha * (1 - p) ** gamma * log_p
    neg = -(1 - alpha) * p**gamma * log_q
    return float(np.mean(t * pos + (1 - t) * neg))


def _priors_by_hand(inputs, classes, tokens):
    """Each class's positive fraction over the decoded GT grids of ``tokens`` (not the popcount)."""
    from laptnet_cli.gt.format import GroundTruth

    gt = GroundTruth.open(inputs["gt"])
    pos = np.zeros(len(classes))
    for token in tokens:
        grids = gt.grids(token)
        pos += [grids[c].astype(bool).sum() for c in classes]
    return pos / (len(tokens) * gt.H * gt.W)


def test_pos_weight_parses_a_number_auto_and_per_class_and_refuses_bad_ones(train_inputs, tmp_path, capsys):
    from laptnet_cli.errors import LaptnetError
    from laptnet_cli.train.loss import parse_pos_weight, resolve_pos_weight

    assert parse_pos_weight("3") == 3.0 and parse_pos_weight("auto") == "auto"
    assert parse_pos_weight("vehicle=2.5, drivable_area=1") == {"vehicle": 2.5, "drivable_area": 1.0}
    classes = ("drivable_area", "vehicle", "human")
    assert list(resolve_pos_weight({"vehicle": 2.5}, classes)) == [2.13, 2.5, 2.13]  # unnamed: the default
    for bad in ("vehicle", "vehicle=x", "vehicle=-1", "=2", "nan", "vehicle=1,vehicle=2"):
        with pytest.raises(LaptnetError, match="--pos-weight"):
            parse_pos_weight(bad)
    for extra, says in ((["--pos-weight", "vehical=2"], "'vehical' is not one of the trained --classes"),
                        (["--loss", "focal", "--pos-weight", "3"], "a setting of --loss bce"),
                        (["--focal-alpha", "1.5", "--loss", "focal"], "--focal-alpha"),
                        (["--bias-init", "zero"], "--bias-init"), (["--accumulate", "0"], "--accumulate"),
                        (["--ncams", "0"], "--ncams")):
        with pytest.raises(SystemExit) as exc:
            _train(train_inputs, tmp_path / "bad", "--steps", "1", *extra)
        assert exc.value.code == 2
        err = capsys.readouterr().err.strip()
        assert says in err and len(err.splitlines()) == 1, err
        assert not (tmp_path / "bad").exists()


def test_bce_per_class_and_focal_equal_their_formulas():
    from laptnet_cli.train.config import TrainConfig
    from laptnet_cli.train.loss import make_loss

    rng = np.random.default_rng(0)
    x = rng.normal(0, 4, (2, 3, 5, 4))
    x[0, 0, 0, :2] = [60.0, -60.0]  # saturated logits: the stable forms stay finite and exact
    t = (rng.random(x.shape) < 0.3).astype(np.float64)
    t[1, 2, 4, 3] = 0.4  # a soft target (a warped cell)
    w = np.array([1.0, 2.5, 7.0])
    cfg = TrainConfig(classes=("a", "b", "c"), pos_weight={"a": 1.0, "b": 2.5, "c": 7.0})
    xt, tt = torch.tensor(x, dtype=torch.float32), torch.tensor(t, dtype=torch.float32)
    x32 = xt.double().numpy()
    got = float(make_loss(cfg, w, torch.device("cpu"))(xt, tt))
    log_p, log_q = -np.logaddexp(0, -x32), -np.logaddexp(0, x32)  # log p, log(1 - p), finite at |x| = 60
    expect = np.mean(-(w[None, :, None, None] * t * log_p + (1 - t) * log_q))
    assert got == pytest.approx(expect, rel=1e-5)
    inner = np.ones_like(x32, bool)
    inner[0, 0, 0, :2] = False  # and the plain formula of _numpy_bce where it is finite
    with np.errstate(divide="ignore"):
        plain = np.mean(-(np.broadcast_to(w[None, :, None, None], x.shape) * t * np.log(_sigmoid(x32))
                          + (1 - t) * np.log(1 - _sigmoid(x32)))[inner])
    assert plain == pytest.approx(
        float(torch.nn.BCEWithLogitsLoss(pos_weight=torch.tensor(w, dtype=torch.float32).view(-1, 1, 1),
                                         reduction="none")(xt, tt)[torch.tensor(inner)].mean()), rel=1e-5)
    for gamma, alpha in ((2.0, 0.25), (0.0, 0.5), (1.5, 0.9)):
        cfg = TrainConfig(loss="focal", focal_gamma=gamma, focal_alpha=alpha)
        got = float(make_loss(cfg, None, torch.device("cpu"))(xt, tt))
        assert np.isfinite(got)
        assert got == pytest.approx(_numpy_focal(x32, t, gamma, alpha), rel=1e-5), (gamma, alpha)
    # gamma 0, alpha 1/2: half the plain BCE (pos_weight 1)
    half = float(make_loss(TrainConfig(loss="focal", focal_gamma=0.0, focal_alpha=0.5), None, "cpu")(xt, tt))
    assert half == pytest.approx(0.5 * float(F.binary_cross_entropy_with_logits(xt, tt)), rel=1e-6)


@pytest.mark.parametrize("extra, flags", [
    (["--pos-weight", "vehicle=4,drivable_area=0.5"], {"pos_weight": {"vehicle": 4.0, "drivable_area": 0.5}}),
    (["--loss", "focal", "--focal-gamma", "1.5", "--focal-alpha", "0.4"],
     {"loss": "focal", "focal_gamma": 1.5, "focal_alpha": 0.4}),
])
def test_the_first_step_loss_of_train_equals_the_formula_on_its_batch(train_inputs, tmp_path, extra, flags):
    run = tmp_path / "run"
    _train(train_inputs, run, "--steps", "1", "--batch-size", "2", "--seed", "3", *extra)
    start = run_start(train_inputs, dict(TINY_FLAGS, steps=1, batch_size=2, seed=3, **flags))
    start.model.train()
    batch = start.ranks[0][0]
    with torch.no_grad():
        x = logits_of(start.model, batch, start.cfg.downsample).double().numpy()
    t = batch["target"].double().numpy()
    if start.cfg.loss == "focal":
        expect = _numpy_focal(x, t, 1.5, 0.4)
    else:
        w = np.array([flags["pos_weight"].get(c, 2.13) for c in start.cfg.classes])
        expect = _numpy_bce(x, t, w)
    assert _losses(run)[0] == pytest.approx(expect, rel=1e-5)


def test_auto_pos_weight_and_prior_bias_come_from_the_training_priors(train_inputs, tmp_path):
    run = tmp_path / "run"
    # lr 1e-9: one Adam step moves each weight by about 1e-9, so last.pt holds the initial bias
    _train(train_inputs, run, "--steps", "1", "--batch-size", "2", "--pos-weight", "auto", "--bias-init", "prior",
           "--lr", "1e-9")
    info = json.loads((run / "config.json").read_text())
    classes = info["config"]["classes"]
    from laptnet_cli.batches.inputs import open_inputs
    from laptnet_cli.train.config import TrainConfig

    cfg = TrainConfig(**dict(TINY_FLAGS, steps=1))
    inputs = open_inputs(train_inputs["root"], "v1.0-synth", train_inputs["gt"], train_inputs["depth"], cfg)
    tokens = inputs.train_tokens
    assert len(tokens) == info["train_samples"]
    p = _priors_by_hand(train_inputs, classes, tokens)
    assert p.max() < 1 and (p > 0).sum() >= 3 and (p == 0).any(), p  # movable_object: none in these 8 samples
    got = info["loss"]
    assert [got["class_prior"][c] for c in classes] == pytest.approx(list(p), rel=1e-12)
    with np.errstate(divide="ignore"):
        weights = np.where(p > 0, np.clip(np.sqrt((1 - p) / p), 1, 50), 50.0)  # a class never seen: the cap
    logit = np.log(np.clip(p, 1e-4, 1) / (1 - np.clip(p, 1e-4, 1)))
    assert [got["pos_weight"][c] for c in classes] == pytest.approx(list(weights), rel=1e-12)
    assert info["config"]["pos_weight"] == "auto"
    bias = torch.load(run / "last.pt", weights_only=True)["state_dict"]["decoder.up2.3.bias"].double().numpy()
    np.testing.assert_allclose(bias, logit, atol=1e-6)
    # and the run's loss used those weights: its first step against the numpy BCE of its batch
    start = run_start(train_inputs, dict(TINY_FLAGS, steps=1, batch_size=2))
    from laptnet_cli.train.loss import set_head_bias

    set_head_bias(start.model, logit)
    start.model.train()
    batch = start.ranks[0][0]
    with torch.no_grad():
        x = logits_of(start.model, batch, start.cfg.downsample).double().numpy()
    assert _losses(run)[0] == pytest.approx(_numpy_bce(x, batch["target"].double().numpy(), weights), rel=1e-5)


def test_accumulate_equals_n_backward_passes_summed_by_hand(train_inputs, tmp_path):
    """--accumulate 3 --batch-size 1: Adam's first moment after step 1 is (1 - beta1) g, g the mean
    of the three micro-batches' gradients, each its own forward and backward (BatchNorm in train
    mode sees one micro-batch at a time, as in the run)."""
    run = tmp_path / "run"
    _train(train_inputs, run, "--steps", "1", "--batch-size", "1", "--accumulate", "3", "--grad-clip", "1e9",
           "--weight-decay", "0", "--seed", "2", "--save-every", "1")
    start = run_start(train_inputs, dict(TINY_FLAGS, steps=1, batch_size=3, seed=2))  # the step's 3 samples
    batch, model = start.ranks[0][0], start.model
    from laptnet_cli.train.loop import split_batch

    model.train()
    model.zero_grad()
    grads = {}
    for k in range(3):
        one = {key: v[k:k + 1] for key, v in batch.items()}  # micro-batch k, cut by hand
        model.zero_grad()
        x = logits_of(model, one, start.cfg.downsample)
        w = torch.full((len(start.cfg.classes), 1, 1), 2.13)
        F.binary_cross_entropy_with_logits(x, one["target"], pos_weight=w).backward()
        for name, p in model.named_parameters():
            grads[name] = grads.get(name, 0) + p.grad.double() / 3
    assert [part["target"].shape[0] for part in split_batch(batch, 3)] == [1, 1, 1]
    ckpt = torch.load(run / "step-000001.pt", weights_only=True)
    state = ckpt["optimizer"]["state"]
    for i, (name, _) in enumerate(model.named_parameters()):
        m = state[i]["exp_avg"].double() / 0.1
        torch.testing.assert_close(m, grads[name], rtol=1e-4, atol=1e-4 * float(grads[name].abs().max()) + 1e-12,
                                   msg=lambda s, name=name: f"{name}: {s}")
    lines = json.loads((run / "config.json").read_text())
    assert lines["steps_per_epoch"] == -(-lines["train_samples"] // 3)


def test_accumulate_splits_points_by_their_sample():
    from laptnet_cli.train.loop import split_batch

    batch = {"target": torch.zeros(4, 1, 2, 2), "points": torch.arange(10.0).view(5, 2),
             "points_batch": torch.tensor([0, 1, 1, 2, 3])}
    a, b = split_batch(batch, 2)
    assert a["points"].tolist() == [[0, 1], [2, 3], [4, 5]] and a["points_batch"].tolist() == [0, 1, 1]
    assert b["points"].tolist() == [[6, 7], [8, 9]] and b["points_batch"].tolist() == [0, 1]


def test_ncams_draws_k_cameras_per_sample_the_same_after_a_resume(train_inputs, tmp_path):
    from laptnet_cli.batches.order import TrainBatches

    start = run_start(train_inputs, dict(TINY_FLAGS, steps=4, batch_size=2, seed=4))
    full = start.ranks[0]
    cut = TrainBatches(full.reader, full.tokens, full.order, 0, 4, full.augment, ncams=4)
    resumed = TrainBatches(full.reader, full.tokens, full.order, 2, 4, full.augment, ncams=4)  # from step 2
    draws, slots = set(), []
    for step in range(4):
        whole, part = full[step], cut[step]
        assert part["images"].shape[1] == 4 and part["grid_from_cam"].shape[1] == 4
        for b in range(2):
            # which 4 of the 6: found by matching each kept camera's pose in the full sample
            keep = [int(np.flatnonzero((whole["grid_from_cam"][b] == g).all(axis=(1, 2)))[0])
                    for g in part["grid_from_cam"][b]]
            assert keep == sorted(set(keep)), keep
            draws.add(tuple(keep))
            slots.append((step, b, tuple(keep)))
            assert torch.equal(part["images"][b], whole["images"][b, keep])
            for key in part:
                if key.startswith("depth_"):
                    assert torch.equal(part[key][b], whole[key][b, keep])
            assert torch.equal(part["target"], whole["target"])  # augmentation draws unchanged
        if step >= 2:
            again = resumed[step - 2]
            assert all(torch.equal(again[k], part[k]) for k in part), f"step {step + 1} after a resume"
    assert len(draws) >= 4, f"8 samples drew only {len(draws)} distinct camera sets: {draws}"
    assert len({keep for step, b, keep in slots if b == 0}) > 1, "a batch slot drew the same cameras every step"


def test_a_resumed_run_with_accumulate_and_ncams_ends_with_the_same_weights(train_inputs, tmp_path):
    knobs = ["--batch-size", "1", "--accumulate", "2", "--ncams", "5", "--seed", "1"]
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    _train(train_inputs, whole, "--steps", "2", *knobs)
    _train(train_inputs, parts, "--steps", "1", *knobs)
    _train(train_inputs, parts, "--steps", "2", "--resume")
    a = torch.load(whole / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(parts / "last.pt", weights_only=True)["state_dict"]
    for name in a:
        assert torch.equal(a[name], b[name]), name


def test_tensorboard_events_read_back_equal_the_metrics_lines(train_inputs, tmp_path):
    from oracles import require

    ea = require("tensorboard.backend.event_processing.event_accumulator")
    run = tmp_path / "run"
    args = ["--batch-size", "2", "--tensorboard", "--val-every", "2", "--val-split", "val", "--log-every", "1",
            "--save-every", "2"]
    _train(train_inputs, run, "--steps", "4", *args)
    # as if killed after step 3's events, before step 4's checkpoint: last.pt back at step 2
    (run / "last.pt").write_bytes((run / "step-000002.pt").read_bytes())
    main(stage_args("train", train_inputs, "--out", str(run), "--steps", "4", "--resume"))  # the same RUN/tb/
    acc = ea.EventAccumulator(str(run / "tb"))
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    lines = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [line["step"] for line in lines] == [1, 2, 3, 4]
    for key in ("loss", "samples_per_second"):
        events = acc.Scalars(f"train/{key}")
        assert [e.step for e in events] == [1, 2, 3, 4]  # one event a step: the cut-off run's 3 and 4 purged
        assert [e.value for e in events] == pytest.approx([line[key] for line in lines], rel=1e-6)
    assert [e.value for e in acc.Scalars("train/lr")] == pytest.approx([1e-3] * 4)
    val = [line for line in lines if "iou" in line]
    assert [line["step"] for line in val] == [2, 4]
    for name in val[0]["iou"]:
        expect = [(line["step"], line["iou"][name]) for line in val if line["iou"][name] is not None]
        got = [(e.step, e.value) for e in acc.Scalars(f"val/iou/{name}")] if expect else []
        assert [s for s, _ in got] == [s for s, _ in expect] and (not expect or f"val/iou/{name}" in tags)
        assert [v for _, v in got] == pytest.approx([v for _, v in expect], rel=1e-6)


def test_tensorboard_pictures_are_viz_pictures_of_each_checkpoint_and_change_no_weight(train_inputs, tmp_path):
    """At each checkpoint, the first and the middle validation sample (chosen here from the dataset's val
    split by hand) drawn as viz draws them with the prediction of the checkpoint written at that step (a model
    built afresh from step-N.pt by viz's Predictor): the decoded PNG equals it pixel for pixel. A cut-off
    run's pictures after its checkpoint are purged on resume; --tensorboard changes no weight."""
    from oracles import require

    ea = require("tensorboard.backend.event_processing.event_accumulator")
    from laptnet_cli.batches.forward import Predictor
    from laptnet_cli.checkpoint import load_checkpoint
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.nuscenes import NuScenesDataset
    from laptnet_cli.pictures import sample_picture

    run, plain = tmp_path / "run", tmp_path / "plain"
    args = ["--batch-size", "2", "--val-every", "2", "--val-split", "val", "--save-every", "2", "--steps", "4"]
    _train(train_inputs, run, "--tensorboard", *args)
    _train(train_inputs, plain, *args)
    a, b = torch.load(run / "last.pt", weights_only=False), torch.load(plain / "last.pt", weights_only=False)
    assert all(torch.equal(a["state_dict"][k], b["state_dict"][k]) for k in b["state_dict"])
    (run / "last.pt").write_bytes((run / "step-000002.pt").read_bytes())  # cut off after step 4's pictures
    main(stage_args("train", train_inputs, "--out", str(run), "--steps", "4", "--resume"))

    dataset = NuScenesDataset(train_inputs["root"], "v1.0-synth")
    gt, depth = GroundTruth.open(train_inputs["gt"]), DepthMaps.open(train_inputs["depth"])
    val = [s.token for s in dataset.samples(["val"])]
    picked = [val[0], val[len(val) // 2]]
    acc = ea.EventAccumulator(str(run / "tb"), size_guidance={ea.IMAGES: 0})
    acc.Reload()
    tags = sorted(acc.Tags()["images"])
    assert tags == [f"samples/val_{k}_{token[:8]}" for k, token in enumerate(picked)]
    for k, token in enumerate(picked):
        events = acc.Images(tags[k])
        assert [e.step for e in events] == [2, 4]  # step 4's first pictures purged, drawn again once
        for event in events:
            ckpt = load_checkpoint(run / f"step-{event.step:06d}.pt")
            grids = Predictor(ckpt, dataset, gt, depth, torch.device("cpu"))(token)
            sample = dataset.sample(token)
            expect = sample_picture(
                dataset, token, gt, depth.get(token), depth.preprocessing,
                predictions=[(f"laptnet at step {event.step}", grids)],
                title=f"{sample.scene_name} ({sample.scene_description}) | sample {token[:8]} | step {event.step}",
            )
            got = cv2.imdecode(np.frombuffer(event.encoded_image_string, np.uint8), cv2.IMREAD_COLOR)  # BGR
            assert got.shape == expect.shape and np.array_equal(got, expect), (token, event.step)
