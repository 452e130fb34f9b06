"""``laptnet export``: a checkpoint's model -> an ONNX or TorchScript file plus its JSON sidecar.

The graph is :class:`~laptnet_cli.export.graph.NamedInputs` around the model the checkpoint builds (eval's
own forward), traced on example inputs with the batch, camera and point counts dynamic. ONNX goes through
``torch.onnx.export(dynamo=True)``, torch 2.13's exporter: its translation of ``index_add_`` sums repeated
indices (the BEV pooling needs that; the deprecated TorchScript-based exporter's does not) and it
handles the data-dependent sizes of the lift (``nonzero``). TorchScript is ``torch.jit.trace``. Both files
are written under temporary names and renamed, the sidecar last; the write rule is
:func:`laptnet_cli.outputs.check_export_files`.
"""

from __future__ import annotations

import contextlib
import io
import logging
import re
import warnings
from pathlib import Path

from laptnet_cli.errors import LaptnetError

FORMATS = ("onnx", "torchscript")
#: The opset torch's exporter translates to natively (lower ones are converted down by onnx).
NATIVE_OPSET = 18
MIN_OPSET, MAX_OPSET = 9, 23


def export(checkpoint, fmt: str, out, opset: int = NATIVE_OPSET) -> tuple[Path, Path]:
    """Write the exported model to ``out`` and its sidecar to ``out + '.json'``; returns both paths."""
    import torch

    from laptnet_cli.checkpoint import load_checkpoint, model_from_checkpoint
    from laptnet_cli.export.format import sidecar, sidecar_bytes
    from laptnet_cli.export.graph import NamedInputs, example_inputs, input_specs
    from laptnet_cli.model import ModelConfig
    from laptnet_cli.outputs import check_export_files
    from laptnet_cli.preprocessing import ImagePreprocessing
    from laptnet_cli.shards import atomic_write_bytes

    if fmt not in FORMATS:
        raise LaptnetError(f"--format: expected one of {', '.join(FORMATS)}, got '{fmt}'")
    if fmt == "onnx" and not MIN_OPSET <= opset <= MAX_OPSET:
        raise LaptnetError(f"--opset: expected {MIN_OPSET} to {MAX_OPSET}, got {opset}")
    model_path, sidecar_path = check_export_files(out, "--out", [("--checkpoint", checkpoint)])
    ckpt = load_checkpoint(checkpoint)
    mcfg = ModelConfig.from_dict(ckpt["model_config"])
    preprocessing = ImagePreprocessing.from_dict(ckpt["preprocessing"], str(checkpoint))
    model = model_from_checkpoint(ckpt, torch.device("cpu"), channels_last=False)
    module = NamedInputs(model, mcfg, preprocessing.final_dim).eval()
    example = example_inputs(mcfg, preprocessing.final_dim)
    specs = input_specs(mcfg, preprocessing.final_dim)
    what = f"{checkpoint} ({mcfg.model})"
    if fmt == "onnx":
        data = onnx_bytes(module, example, specs, opset, what)
    else:
        data = torchscript_bytes(module, example, specs)
    record = sidecar(ckpt, mcfg, preprocessing, Path(checkpoint).absolute(), model_path.name, data, fmt,
                     opset if fmt == "onnx" else None)
    atomic_write_bytes(model_path, data)
    try:
        atomic_write_bytes(sidecar_path, sidecar_bytes(record))
    except BaseException:
        model_path.unlink(missing_ok=True)  # no model file without the sidecar that says how to feed it
        raise
    return model_path, sidecar_path


def torchscript_bytes(module, example, specs) -> bytes:
    """``torch.jit.trace`` of the module, its graph inputs named as the specs, saved to bytes."""
    import torch

    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # TracerWarnings about Python ints of sizes: the sizes are traced
        traced = torch.jit.trace(module, example, check_trace=False)
        for value, spec in zip(list(traced.graph.inputs())[1:], specs, strict=True):
            value.setDebugName(spec["name"])
        buffer = io.BytesIO()
        torch.jit.save(traced, buffer)  # deprecated in torch 2.13 (for torch.export), still the TorchScript format
    return buffer.getvalue()


def _dynamic_shapes(specs):
    import torch

    dims = {}
    return (tuple({k: dims.setdefault(axis, torch.export.Dim(axis, min=1)) for k, axis in enumerate(spec["shape"])
                   if isinstance(axis, str)} for spec in specs),)


@contextlib.contextmanager
def _quiet():
    """The exporter's progress lines (stdout), warnings and log records (torch.onnx, onnxscript, onnx_ir) off
    the user's terminal: the command's own one line is what a person reads."""
    before = logging.root.manager.disable
    try:
        logging.disable(logging.CRITICAL)
        with contextlib.redirect_stdout(io.StringIO()), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            yield
    finally:
        logging.disable(before)


def onnx_bytes(module, example, specs, opset: int, what: str) -> bytes:
    """The ONNX model (one file, weights inside) at ``opset``; LaptnetError naming the operator that
    cannot be exported or converted to that opset."""
    import torch

    try:
        import onnx
        import onnxscript  # noqa: F401 - torch.onnx.export(dynamo=True) needs it
    except ImportError as exc:
        raise LaptnetError(f"--format onnx: needs the '{exc.name}' package (pip install 'laptnet[export]': onnx, "
                           "onnxscript)") from None
    try:
        with _quiet(), torch.no_grad():
            program = torch.onnx.export(module, example, None, dynamo=True, opset_version=max(opset, NATIVE_OPSET),
                                        input_names=[s["name"] for s in specs], output_names=["logits"],
                                        dynamic_shapes=_dynamic_shapes(specs), external_data=False, optimize=True)
    except Exception as exc:  # noqa: BLE001 - whatever the exporter raises: one line naming the op
        raise LaptnetError(f"--format onnx: cannot export {what}: {unsupported_operator(exc)}") from None
    proto = program.model_proto
    if opset < NATIVE_OPSET:
        try:
            proto = onnx.version_converter.convert_version(proto, opset)
        except Exception as exc:  # noqa: BLE001 - onnx's adapters raise RuntimeError with the reason
            raise LaptnetError(f"--opset {opset}: cannot export {what}: {conversion_failure(exc)}; use --opset "
                               f"{NATIVE_OPSET} or higher") from None
    return proto.SerializeToString()


def _chain(exc: BaseException):
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or exc.__context__


def unsupported_operator(exc: BaseException) -> str:
    """The operator an exporter failure is about, in one line: 'no ONNX translation of aten.sort.stable'."""
    for err in _chain(exc):
        text = str(err)
        found = re.search(r"OpOverload\(op='([\w.]+)', overload='(\w+)'\)", text)
        if found:
            return f"no ONNX translation of {found.group(1)}.{found.group(2)}"
        found = re.search(r"operator '?(aten::\w+)'?", text)
        if found:
            return f"no ONNX translation of {found.group(1)}"
    lines = [line.strip() for err in _chain(exc) for line in str(err).splitlines() if line.strip()]
    return lines[0] if lines else type(exc).__name__


def conversion_failure(exc: BaseException) -> str:
    """onnx's version-converter failure in one line: 'Scatter reduction 'max' and 'min' are not supported
    when downgrading to opset 17 (ONNX ScatterElements)'."""
    text = str(exc).strip()
    found = re.search(r"adapters/(\w+?)_\d+_\d+\.h:\d+: \w+: (?:Assertion `.*?` failed: )?(.*)", text)
    if found:
        return f"{found.group(2).strip()} (ONNX {found.group(1).capitalize()})"
    return text.splitlines()[0] if text else type(exc).__name__
