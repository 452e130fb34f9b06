"""laptnet export: the ONNX file (run by onnxruntime, the oracle) and the TorchScript file (torch.jit.load)
give each checkpoint's own logits on real batches of the synthetic dataset, read by eval's own loader, for
all four models, batch sizes 1 and 2 (and, for the LiDAR models, point counts other than the export's);
the sidecar says what the graph takes; an operator an opset lacks is a one-line error; the write rule."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest
import torch

from laptnet_cli.cli import main
from oracles import require
from stage_args import stage_args

TINY = ["--encoder", "resnet18", "--encoder-width", "8", "--channels", "16", "--decoder-width", "8"]
MODELS = {  # model -> its extra train options (the multi-scale LAPTNet models use both depth factors; the point
    # models one of each point-feature setting: pointpillars the default xyzit, (P, 5) points, of 3 sweeps)
    "laptnet": ["--downsample", "16", "--downsample", "8"],
    "laptnet-pp": ["--downsample", "16", "--downsample", "8", "--point-features", "xyzi"],
    "lss": [],
    "pointpillars": ["--nsweeps", "3"],
}
POINT_WIDTH = {"laptnet-pp": 4, "pointpillars": 5}


@pytest.fixture(scope="module")
def checkpoints(train_inputs, tmp_path_factory):
    """One briefly trained checkpoint of each model (its weights moved off their initial values)."""
    out = {}
    for model, extra in MODELS.items():
        run = tmp_path_factory.mktemp("export") / model
        main(stage_args("train", train_inputs, "--out", str(run), *TINY, "--model", model, *extra, "--steps", "2",
                        "--val-every", "2", "--batch-size", "2", "--precision", "fp32", "--workers", "0",
                        "--lr", "3e-2"))
        out[model] = run / "last.pt"
    return out


def _batches(train_inputs, ckpt_path):
    """Two real eval batches (2 samples, then 1 other sample) through eval's reader, collate and to_device,
    and the checkpoint's own logits of each (laptnet_cli.batches.forward.forward, the pass eval makes)."""
    from laptnet_cli.batches.collate import collate_eval, to_device
    from laptnet_cli.batches.forward import forward
    from laptnet_cli.batches.reader import EvalSamples, SampleReader
    from laptnet_cli.checkpoint import load_checkpoint, model_from_checkpoint
    from laptnet_cli.depth.format import DepthMaps
    from laptnet_cli.gt.format import GroundTruth
    from laptnet_cli.model import ModelConfig
    from laptnet_cli.preprocessing import ImagePreprocessing
    from laptnet_cli.runtime import load_dataset

    ckpt = load_checkpoint(ckpt_path)
    gt, depth = GroundTruth.open(train_inputs["gt"]), DepthMaps.open(train_inputs["depth"])
    dataset = load_dataset(train_inputs["root"], "v1.0-synth", None, False)
    reader = SampleReader.for_model(ModelConfig.from_dict(ckpt["model_config"]), dataset, gt.out, depth.out,
                                    ckpt["classes"], ImagePreprocessing.from_dict(ckpt["preprocessing"]), gt.grid)
    samples = EvalSamples(reader, gt.tokens[:2] + gt.tokens[5:6])
    model = model_from_checkpoint(ckpt, torch.device("cpu"), channels_last=False)
    factors = tuple(int(d) for d in ckpt["downsample"])
    out = []
    for items in ([samples[0], samples[1]], [samples[2]]):
        batch = to_device(collate_eval(items), torch.device("cpu"), False)
        with torch.no_grad():
            out.append((batch, forward(model, batch, factors).numpy()))
    return out


def _inputs(batch: dict, sidecar: dict) -> dict:
    """The graph's named inputs from an eval batch, as the sidecar lists them."""
    named = {}
    for spec in sidecar["inputs"]:
        name = spec["name"]
        value = torch.arange(batch["target"].shape[0]) if name == "samples" else batch[name]
        named[name] = value.numpy().astype(spec["dtype"])
    return named


def _close(got, want):
    assert got.shape == want.shape and got.dtype == np.float32
    scale = float(np.abs(want).max())
    assert scale > 1e-3  # trained weights: the logits say something
    assert float(np.abs(got - want).max()) <= 1e-4 * scale, (float(np.abs(got - want).max()), scale)


@pytest.fixture(scope="module")
def exports(checkpoints, tmp_path_factory):
    """model -> (ONNX file, TorchScript file), each written once by ``laptnet export`` when first asked for."""
    made = {}

    def get(model):
        if model not in made:
            folder = tmp_path_factory.mktemp(f"exported-{model}")
            for name, fmt in (("model.onnx", "onnx"), ("model.pt", "torchscript")):
                main(["export", "--checkpoint", str(checkpoints[model]), "--format", fmt, "--out", str(folder / name)])
            made[model] = (folder / "model.onnx", folder / "model.pt")
        return made[model]

    return get


@pytest.mark.filterwarnings("ignore:`torch.jit.load` is deprecated:DeprecationWarning")
@pytest.mark.parametrize("model", list(MODELS))
def test_onnxruntime_and_torchscript_give_the_checkpoints_own_logits(model, checkpoints, exports, train_inputs):
    ort = require("onnxruntime")
    onnx_file, ts_file = exports(model)
    onnx_side = json.loads(onnx_file.with_name("model.onnx.json").read_text())
    ts_side = json.loads(ts_file.with_name("model.pt.json").read_text())
    assert onnx_side["inputs"] == ts_side["inputs"] and ts_side["runtime"] == "torchscript"
    session = ort.InferenceSession(str(onnx_file), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == [s["name"] for s in onnx_side["inputs"]]
    assert [o.name for o in session.get_outputs()] == ["logits"]
    scripted = torch.jit.load(str(ts_file))
    point_counts = set()
    for batch, want in _batches(train_inputs, checkpoints[model]):
        named = _inputs(batch, onnx_side)
        if "points" in named:
            point_counts.add(len(named["points"]))
            assert named["points"].shape[1] == POINT_WIDTH[model]
            if model == "pointpillars":  # the time lags of 3 real sweeps reach the graph (key frame 0)
                assert named["points"][:, 4].min() == 0 and 0.09 < named["points"][:, 4].max() < 0.11
        _close(session.run(["logits"], named)[0], want)
        with torch.no_grad():
            _close(scripted(*[torch.from_numpy(v) for v in named.values()]).numpy(), want)
    if model in ("laptnet-pp", "pointpillars"):
        assert len(point_counts) == 2 and 256 not in point_counts  # P dynamic: neither is the export's


def test_the_sidecar_says_what_the_graph_takes(checkpoints, exports):
    from laptnet_cli.checkpoint import load_checkpoint

    ckpt = load_checkpoint(checkpoints["laptnet-pp"])
    out = exports("laptnet-pp")[0]
    side = json.loads(out.with_name("model.onnx.json").read_text())
    assert side["format"] == "laptnet-export" and side["runtime"] == "onnx" and side["opset"] == 18
    assert side["file"] == "model.onnx" and side["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    assert side["model"] == "laptnet-pp" and side["model_config"] == ckpt["model_config"]
    assert side["classes"] == ckpt["classes"] and side["downsample"] == [16, 8] and side["step"] == ckpt["step"]
    assert side["grid"] == {"xbound": [-32.0, 32.0, 1.0], "ybound": [-32.0, 32.0, 1.0], "zbound": [-10.0, 10.0]}
    assert side["preprocessing"] == ckpt["preprocessing"] and side["preprocessing"]["final_dim"] == [64, 176]
    assert side["normalisation"]["mean"] == [0.485, 0.456, 0.406] and side["lidar"] == ckpt["lidar"]
    assert side["points"] == {"nsweeps": 1, "min_distance": ckpt["model_config"]["min_distance"], "max_points": 32,
                              "point_features": "xyzi"}
    assert side["inputs"] == [
        {"name": "images", "dtype": "float32", "shape": ["B", "N", 3, 64, 176]},
        {"name": "inv_intrinsics", "dtype": "float32", "shape": ["B", "N", 3, 3]},
        {"name": "grid_from_cam", "dtype": "float32", "shape": ["B", "N", 4, 4]},
        {"name": "depth_16", "dtype": "float32", "shape": ["B", "N", 4, 11]},
        {"name": "depth_8", "dtype": "float32", "shape": ["B", "N", 8, 22]},
        {"name": "points", "dtype": "float32", "shape": ["P", 4]},
        {"name": "points_batch", "dtype": "int64", "shape": ["P"]},
    ]
    assert side["outputs"] == [{"name": "logits", "dtype": "float32", "shape": ["B", len(ckpt["classes"]), 64, 64]}]
    onnx = require("onnx")
    graph = onnx.load(str(out)).graph
    dims = {i.name: [d.dim_param or d.dim_value for d in i.type.tensor_type.shape.dim] for i in graph.input}
    assert dims["images"][2:] == [3, 64, 176] and dims["points"][1] == 4
    assert all(isinstance(dims[n][0], str) for n in dims)  # B (and P) are dynamic axes of the file itself


def test_an_operator_the_opset_lacks_is_a_one_line_error(checkpoints, tmp_path, capsys):
    out = tmp_path / "pillars.onnx"
    with pytest.raises(SystemExit) as exit_info:
        main(["export", "--checkpoint", str(checkpoints["pointpillars"]), "--format", "onnx", "--out", str(out),
              "--opset", "17"])
    err = capsys.readouterr().err.strip()
    assert exit_info.value.code == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("error: --opset 17: cannot export") and "Scatter reduction 'max'" in err, err
    assert not out.exists() and not (tmp_path / "pillars.onnx.json").exists()


def test_export_writes_only_its_own_files(checkpoints, tmp_path, capsys):
    out = tmp_path / "model.pt"
    out.write_bytes(b"someone's file")
    args = ["export", "--checkpoint", str(checkpoints["lss"]), "--format", "torchscript", "--out", str(out)]
    with pytest.raises(SystemExit):
        main(args)
    assert "is not a file laptnet export wrote" in capsys.readouterr().err and out.read_bytes() == b"someone's file"
    out.unlink()
    main(args)
    out.with_name("model.pt.json").write_text(out.with_name("model.pt.json").read_text().replace('"step"', '"old"'))
    main(args)  # its own file (named with its sha256 by the sidecar beside it): replaced, sidecar and all
    side = json.loads(out.with_name("model.pt.json").read_text())
    assert "step" in side and side["sha256"] == hashlib.sha256(out.read_bytes()).hexdigest()
    with pytest.raises(SystemExit):  # never onto the checkpoint it reads
        main(["export", "--checkpoint", str(checkpoints["lss"]), "--format", "onnx", "--out", str(checkpoints["lss"])])
    assert "an input of this command" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main([*args[:3], "--format", "tflite", "--out", str(tmp_path / "x")])
    assert "--format: expected one of onnx, torchscript, got 'tflite'" in capsys.readouterr().err


def test_eval_on_onnxruntime_gives_the_report_of_eval_on_torch(checkpoints, train_inputs, tmp_path, capsys):
    """The documented tolerance (docs/export.md): a cell may flip only where the logit is within float rounding
    of 0, so each intersection and union may differ by at most 0.1% of the union (IoU by 1e-3). The LiDAR-only
    model: the quickest to export (the forward of every model is compared above)."""
    require("onnxruntime")
    reports = {}
    for runtime in ("torch", "onnxruntime"):
        report = tmp_path / f"{runtime}.json"
        main(stage_args("eval", train_inputs, "--checkpoint", str(checkpoints["pointpillars"]), "--split", "all",
                        "--condition", "all", "--condition", "night", "--distance-bands", "0,20,45", "--device", "cpu",
                        "--precision", "fp32", "--workers", "0", "--report", str(report), "--runtime", runtime))
        reports[runtime] = json.loads(report.read_text())
    torch_rows, ort_rows = reports["torch"]["rows"], reports["onnxruntime"]["rows"]
    assert len(torch_rows) == len(ort_rows) >= 2
    for a, b in zip(torch_rows, ort_rows, strict=True):
        assert {k: v for k, v in a.items() if k != "classes"} == {k: v for k, v in b.items() if k != "classes"}
        assert a["classes"].keys() == b["classes"].keys()
        for name, cell in a["classes"].items():
            other = b["classes"][name]
            for key in ("intersection", "union"):
                assert abs(cell[key] - other[key]) <= 1e-3 * max(cell["union"], 1), (name, key, cell, other)
            if cell["iou"] is not None:
                assert abs(cell["iou"] - other["iou"]) <= 1e-3
    assert sum(c["union"] for r in torch_rows for c in r["classes"].values()) > 100  # the rows count something
    with pytest.raises(SystemExit):
        main(stage_args("eval", train_inputs, "--checkpoint", str(checkpoints["pointpillars"]), "--device", "cpu",
                        "--precision", "bf16", "--runtime", "onnxruntime"))
    assert "--runtime onnxruntime: runs in fp32, not --precision bf16" in capsys.readouterr().err
