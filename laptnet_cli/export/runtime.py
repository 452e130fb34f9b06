"""``laptnet eval --runtime onnxruntime``: eval's forward through an onnxruntime CPU session.

The checkpoint's model is exported in memory exactly as ``laptnet export --format onnx`` writes it
(:func:`~laptnet_cli.export.stage.onnx_bytes` of :class:`~laptnet_cli.export.graph.NamedInputs`), once per
checkpoint, then every batch runs in onnxruntime instead of torch: on a 2-core CPU it ran the demo's and the
paper's LAPTNet in about half the time of torch's fp32 forward (docs/export.md, bench/bench_export.py).
"""

from __future__ import annotations

from laptnet_cli.errors import LaptnetError

RUNTIMES = ("torch", "onnxruntime")


def check_runtime(runtime: str, device, precision: str) -> None:
    """LaptnetError for a runtime that cannot run here: onnxruntime is CPU and fp32 only."""
    if runtime not in RUNTIMES:
        raise LaptnetError(f"--runtime: expected one of {', '.join(RUNTIMES)}, got '{runtime}'")
    if runtime == "onnxruntime":
        if device.type != "cpu":
            raise LaptnetError(f"--runtime onnxruntime: runs on the CPU, not on {device}; give --device cpu")
        if precision not in ("auto", "fp32"):
            raise LaptnetError(f"--runtime onnxruntime: runs in fp32, not --precision {precision}")


class OnnxForward:
    """``__call__(batch)`` -> logits (B, n, H, W) float32 torch tensor, of a batch as eval's loader gives it."""

    def __init__(self, ckpt: dict, what: str, threads: int):
        import torch

        try:
            import onnxruntime as ort
        except ImportError:
            raise LaptnetError("--runtime onnxruntime: needs the onnxruntime package (pip install onnxruntime)") \
                from None
        from laptnet_cli.checkpoint import model_from_checkpoint
        from laptnet_cli.export.graph import NamedInputs, example_inputs, input_specs
        from laptnet_cli.export.stage import NATIVE_OPSET, onnx_bytes
        from laptnet_cli.model import ModelConfig
        from laptnet_cli.preprocessing import ImagePreprocessing

        mcfg = ModelConfig.from_dict(ckpt["model_config"])
        final_dim = ImagePreprocessing.from_dict(ckpt["preprocessing"], what).final_dim
        model = model_from_checkpoint(ckpt, torch.device("cpu"), channels_last=False)
        self.specs = input_specs(mcfg, final_dim)
        data = onnx_bytes(NamedInputs(model, mcfg, final_dim).eval(), example_inputs(mcfg, final_dim), self.specs,
                          NATIVE_OPSET, f"{what} ({mcfg.model})")
        options = ort.SessionOptions()
        options.intra_op_num_threads, options.inter_op_num_threads = max(1, int(threads)), 1
        options.log_severity_level = 3  # no warnings about constant folding on the user's terminal
        self.session = ort.InferenceSession(data, options, providers=["CPUExecutionProvider"])

    def __call__(self, batch: dict):
        import numpy as np
        import torch

        size = batch["target"].shape[0]
        feed = {s["name"]: np.ascontiguousarray(np.arange(size) if s["name"] == "samples"  # (channels_last images)
                                                else batch[s["name"]].cpu().numpy(), dtype=s["dtype"])
                for s in self.specs}
        return torch.from_numpy(self.session.run(["logits"], feed)[0])
