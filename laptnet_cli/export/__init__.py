"""``laptnet export``: a checkpoint's model as an ONNX or TorchScript file with named tensor inputs.

``graph`` (the thin wrapper with named inputs around the checkpoint's own model, and the example
inputs it is traced with), ``format`` (the JSON sidecar beside the file) and ``stage`` (the command:
load, trace or export, write both files by the write rule).
"""
