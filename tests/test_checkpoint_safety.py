"""Checkpoints that must be refused with one line naming the file (issue 20): weights that do not fit
their model_config, non-finite weights (and the training run that would write them), an unknown
model, code-carrying pickles; a full disk while checkpointing; a stray shard beside a manifest."""

from __future__ import annotations

import errno
import itertools
import shutil

import pytest
import torch

from laptnet_cli.cli import main
from stage_args import stage_args

SMALL = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "16", "--decoder-width", "8",
         "--downsample", "16", "--downsample", "8", "--workers", "0"]


def _cli(argv, capsys) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``laptnet ARGV``."""
    code = 0
    try:
        main(argv)
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _edited(trained_run, tmp_path, edit, name="edited.pt"):
    """A copy of the session run's best.pt with ``edit(dict)`` applied."""
    ckpt = torch.load(trained_run / "best.pt", map_location="cpu", weights_only=True)
    edit(ckpt)
    path = tmp_path / "checkpoints" / name  # a folder of its own: viz's --out may not lie in its input's
    path.parent.mkdir(exist_ok=True)
    torch.save(ckpt, path)
    return path


def _one_line_error(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines[0]


def _refused_everywhere(path, train_inputs, tmp_path, capsys, needles) -> dict:
    """eval and viz exit 2 with one line, verify exits 1; each names ``path`` and every needle."""
    from laptnet_cli.gt.format import GroundTruth

    token = GroundTruth.open(train_inputs["gt"], verify=False).tokens[0]
    out = {}
    code, _, err = _cli(stage_args("eval", train_inputs, "--checkpoint", str(path), "--workers", "0",
                                   "--device", "cpu"), capsys)
    out["eval"] = _one_line_error(err)
    assert code == 2
    code, _, err = _cli(stage_args("viz", train_inputs, "--checkpoint", str(path), "--sample", token, "--out",
                                   str(tmp_path / "pictures"), "--device", "cpu"), capsys)
    out["viz"] = _one_line_error(err)
    assert code == 2
    assert not any((tmp_path / "pictures").glob("*.png"))
    code, stdout, _ = _cli(["verify", str(path)], capsys)
    assert code == 1
    out["verify"] = stdout.strip().splitlines()[0]
    for line in out.values():
        assert str(path) in line
        for needle in needles:
            assert needle in line, line
    return out


def test_weights_that_do_not_fit_the_model_config_are_refused(trained_run, train_inputs, tmp_path, capsys):
    def wider_decoder(ckpt):
        ckpt["model_config"]["decoder_width"] = 16

    path = _edited(trained_run, tmp_path, wider_decoder)
    lines = _refused_everywhere(path, train_inputs, tmp_path, capsys, ["do not fit its model_config", "decoder."])
    assert "size mismatch" in lines["eval"]


def test_a_missing_tensor_is_named(trained_run, train_inputs, tmp_path, capsys):
    def drop(ckpt):
        del ckpt["state_dict"][next(k for k in ckpt["state_dict"] if k.startswith("decoder."))]

    ckpt = torch.load(trained_run / "best.pt", weights_only=True)
    dropped = next(k for k in ckpt["state_dict"] if k.startswith("decoder."))
    path = _edited(trained_run, tmp_path, drop)
    code, stdout, _ = _cli(["verify", str(path)], capsys)
    assert code == 1
    assert stdout.startswith(f"{path}: weights do not fit its model_config (missing: {dropped}); ")


@pytest.mark.parametrize("how", ["nan", "inf-buffer"])
def test_non_finite_weights_are_refused(trained_run, train_inputs, tmp_path, capsys, how):
    def poison(ckpt):
        for name, value in ckpt["state_dict"].items():
            if value.is_floating_point() and (how == "nan" or name.endswith("running_var")):
                value.fill_(float("nan") if how == "nan" else float("inf"))

    path = _edited(trained_run, tmp_path, poison)
    first = next(k for k, v in torch.load(path, weights_only=True)["state_dict"].items() if v.is_floating_point()
                 and not torch.isfinite(v).all())
    _refused_everywhere(path, train_inputs, tmp_path, capsys, ["not finite", first])


def test_a_run_with_non_finite_weights_fails_verify(trained_run, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    ckpt = torch.load(run / "best.pt", weights_only=True)
    next(v for v in ckpt["state_dict"].values() if v.is_floating_point()).fill_(float("inf"))
    torch.save(ckpt, run / "best.pt")
    code, stdout, _ = _cli(["verify", str(run)], capsys)
    assert code == 1
    assert f"{run / 'best.pt'}: weights are not finite" in stdout


def test_a_diverging_run_stops_before_writing_its_checkpoint(train_inputs, tmp_path, capsys):
    run = tmp_path / "run"
    code, _, err = _cli(stage_args("train", train_inputs, "--out", str(run), *SMALL, "--steps", "4",
                                   "--val-every", "2", "--lr", "1e6", "--grad-clip", "0"), capsys)
    line = _one_line_error(err.strip().splitlines()[-1])
    assert code == 2
    assert "training diverged at step 2: " in line and "inf or NaN" in line and "no checkpoint was written" in line
    assert not (run / "best.pt").exists() and not (run / "last.pt").exists()


def test_weights_going_bad_after_a_checkpoint_keep_it(train_inputs, tmp_path, capsys, monkeypatch):
    import laptnet_cli.train.loop as loop

    real, calls = loop.evaluate_iou, []

    def evaluate(model, *args, **kwargs):  # the second validation finds a BN statistic blown up (the loss stays finite)
        calls.append(1)
        if len(calls) == 2:
            next(v for k, v in model.state_dict().items() if k.endswith("running_var")).fill_(float("inf"))
        return real(model, *args, **kwargs)

    monkeypatch.setattr(loop, "evaluate_iou", evaluate)
    run = tmp_path / "run"
    code, _, err = _cli(stage_args("train", train_inputs, "--out", str(run), *SMALL, "--steps", "4",
                                   "--val-every", "2"), capsys)
    line = _one_line_error(err.strip().splitlines()[-1])
    assert code == 2
    assert line.startswith("error: training diverged at step 4: encoder.")
    assert f"({run / 'last.pt'} and best.pt of an earlier step are kept)" in line
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 2
    code, stdout, _ = _cli(["verify", str(run / "last.pt")], capsys)
    assert code == 0, stdout


def test_a_non_finite_loss_stops_with_its_step(train_inputs, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.nn.BCEWithLogitsLoss, "forward", lambda self, x, y: (x * float("nan")).mean())
    run = tmp_path / "run"
    code, _, err = _cli(stage_args("train", train_inputs, "--out", str(run), *SMALL, "--steps", "2",
                                   "--val-every", "2"), capsys)
    assert code == 2
    assert "training diverged at step 1: loss is nan" in err.strip().splitlines()[-1]
    assert not (run / "last.pt").exists()


@pytest.mark.parametrize("failing", ["last.pt", "best.pt"])
def test_a_full_disk_names_the_checkpoint_and_what_is_kept(train_inputs, tmp_path, capsys, monkeypatch, failing):
    import laptnet_cli.shards as shards

    real, writes = shards.atomic_write_bytes, []

    def full_disk(path, data):
        if path.name == failing:
            writes.append(path)
            if len(writes) > 1:  # the first checkpoint goes through, the second finds the disk full
                raise OSError(errno.ENOSPC, "No space left on device")
        real(path, data)

    monkeypatch.setattr(shards, "atomic_write_bytes", full_disk)
    run = tmp_path / "run"
    argv = stage_args("train", train_inputs, "--out", str(run), *SMALL, "--steps", "4", "--val-every", "2",
                      "--lr", "3e-3")
    if failing == "best.pt":  # best.pt is written at a checkpoint only when the IoU improved: make it improve
        rising = itertools.count()
        monkeypatch.setattr("laptnet_cli.iou.IoUCounts.mean_iou", lambda self: float(next(rising)))
    code, _, err = _cli(argv, capsys)
    line = _one_line_error(err.strip().splitlines()[-1])
    assert code == 2
    steps = {name: torch.load(run / name, weights_only=True)["step"] for name in ("last.pt", "best.pt")}
    assert steps["last.pt"] == 2
    assert line.startswith(f"error: {run / failing}: cannot write the checkpoint of step 4 (No space left on "
                           "device); ")
    assert f"the checkpoints in {run} are intact (last.pt of step 2 and best.pt of step {steps['best.pt']})" in line
    assert "--resume goes on from step 2" in line
    assert not list(run.glob(".*tmp*"))
    assert len(writes) == 2
    monkeypatch.setattr(shards, "atomic_write_bytes", real)
    code, _, err = _cli(argv + ["--resume"], capsys)
    assert code == 0, err
    assert torch.load(run / "last.pt", weights_only=True)["step"] == 4


def test_an_unknown_model_names_the_checkpoint(trained_run, train_inputs, tmp_path, capsys):
    def rename(ckpt):
        ckpt["model"] = ckpt["model_config"]["model"] = "resnet-unet"

    path = _edited(trained_run, tmp_path, rename)
    lines = _refused_everywhere(path, train_inputs, tmp_path, capsys, ["model: expected one of laptnet, lss"])
    assert lines["eval"].startswith(f"error: {path}: model_config: ")


def test_a_code_carrying_checkpoint_is_refused_for_safety(trained_run, tmp_path, capsys):
    ckpt = torch.load(trained_run / "best.pt", weights_only=True)
    ckpt["hook"] = print
    path = tmp_path / "code.pt"
    torch.save(ckpt, path)
    code, stdout, _ = _cli(["verify", str(path)], capsys)
    assert code == 1
    line = stdout.strip().splitlines()[0]
    assert line.startswith(f"{path}: holds objects that are not tensors (print; refused for safety")
    assert "truncated" not in line and "Weights only" not in line


def test_a_truncated_checkpoint_is_called_so(trained_run, tmp_path, capsys):
    data = (trained_run / "best.pt").read_bytes()
    for name, content in (("cut.pt", data[: len(data) // 2]), ("noise.pt", bytes(range(256)) * 8),
                          ("empty.pt", b"")):
        (tmp_path / name).write_bytes(content)
        code, stdout, _ = _cli(["verify", str(tmp_path / name)], capsys)
        assert code == 1
        line = stdout.strip().splitlines()[0]
        assert line.startswith(f"{tmp_path / name}: not a readable checkpoint (truncated"), line
        assert line.endswith("write it again"), line
        assert "not tensors" not in line


def test_verify_reports_a_stray_shard(train_inputs, tmp_path, capsys):
    gt = tmp_path / "gt"
    shutil.copytree(train_inputs["gt"], gt)
    code, stdout, _ = _cli(["verify", str(gt)], capsys)
    assert code == 0, stdout
    first = sorted(gt.glob("part-*"))[0]
    shutil.copy(first, gt / f"part-00009{first.suffix}")
    code, stdout, _ = _cli(["verify", str(gt)], capsys)
    assert code == 1
    assert f"{gt / f'part-00009{first.suffix}'}: shard file not listed in {gt / 'manifest.json'}" in stdout


def test_a_train_config_of_today_s_refusal_is_read_by_eval_and_refused_by_resume_and_verify(
        trained_run, train_inputs, tmp_path, capsys):
    """checkpoint.py imports no train/ (issue 31): eval takes a checkpoint whose train_config today's
    TrainConfig refuses (it reads only model_config and the weights); --resume, which reads train_config,
    refuses it in one line naming the file; verify names it too."""
    def old_option(ckpt):
        ckpt["train_config"]["lr_schedule"] = "warp"  # an option value this version does not know

    path = _edited(trained_run, tmp_path, old_option)
    code, _, err = _cli(stage_args("eval", train_inputs, "--checkpoint", str(path), "--workers", "0",
                                   "--device", "cpu"), capsys)
    assert code == 0, err
    code, stdout, _ = _cli(["verify", str(path)], capsys)
    assert code == 1
    assert stdout.startswith(f"{path}: train_config: --lr-schedule: 'warp' is not one of constant, cosine"), stdout

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    ckpt = torch.load(run / "last.pt", weights_only=True)
    old_option(ckpt)
    torch.save(ckpt, run / "last.pt")
    code, stdout, _ = _cli(["verify", str(run)], capsys)
    assert code == 1 and f"{run / 'last.pt'}: train_config: --lr-schedule" in stdout, stdout
    code, _, err = _cli(stage_args("train", train_inputs, "--out", str(run), "--resume", "--steps", "22",
                                   "--workers", "0"), capsys)
    assert code == 2
    assert _one_line_error(err) == f"error: {run / 'last.pt'}: train_config: --lr-schedule: 'warp' is not one of " \
        "constant, cosine"
