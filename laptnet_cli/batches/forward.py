"""What a model predicts for a batch or a sample: the one forward pass that eval, viz, validation and the
benchmarks share (:func:`forward`), and the prediction of one sample (:func:`predict_grids`; from a
checkpoint, :class:`Predictor`, viz)."""

from __future__ import annotations


def forward(model, batch: dict, factors) -> torch.Tensor:  # noqa: F821
    """logits (B, n, H, W) of a device batch, given to the model as its ``reads`` say (images and
    camera geometry, depth maps, LiDAR points: laptnet_cli.model.MODEL_READS). ``model`` may be a
    DistributedDataParallel wrapper."""
    reads = getattr(model, "module", model).reads
    if reads == ("points",):  # the LiDAR-only model
        return model(batch["points"], batch["points_batch"], batch["target"].shape[0])
    depth = {d: batch[f"depth_{d}"] for d in factors} if "depth" in reads else None  # {d: (B, N, fH/d, fW/d)}
    extra = {"points": batch["points"], "points_batch": batch["points_batch"]} if "points" in reads else {}
    return model(batch["images"], depth, batch["inv_intrinsics"], batch["grid_from_cam"], **extra)


class Predictor:
    """{class: bool (H, W)} per sample from a checkpoint (logit > 0); the model is built once."""

    def __init__(self, ckpt: dict, dataset, gt, depth, device):
        from laptnet_cli.batches.reader import SampleReader
        from laptnet_cli.checkpoint import model_from_checkpoint
        from laptnet_cli.model import ModelConfig
        from laptnet_cli.preprocessing import ImagePreprocessing

        self.classes = list(ckpt["classes"])
        self.factors = tuple(int(d) for d in ckpt["downsample"])
        self.device = device
        self.model = model_from_checkpoint(ckpt, device, channels_last=False)
        preprocessing = ImagePreprocessing.from_dict(ckpt["preprocessing"])  # the depth folder's, when given (checked)
        self.reader = SampleReader.for_model(ModelConfig.from_dict(ckpt["model_config"]), dataset, gt.out,
                                             depth.out if depth is not None else None, self.classes, preprocessing,
                                             gt.grid)

    def __call__(self, token: str) -> dict:
        return predict_grids(self.model, self.reader.read(token), self.factors, self.classes, self.device)


def predict_grids(model, sample: dict, factors, classes, device, channels_last: bool = False,
                  precision: str = "fp32") -> dict:
    """{class: bool (H, W)} (logit > 0) of one :meth:`SampleReader.read` sample, without gradients; the
    model's mode is the caller's (eval for a prediction)."""
    import torch

    from laptnet_cli.batches.collate import collate, to_device
    from laptnet_cli.device import autocast

    batch = to_device(collate([sample]), device, channels_last)
    with torch.no_grad(), autocast(device, precision):
        logits = forward(model, batch, factors)[0].float().cpu().numpy()  # (n, H, W)
    return {name: logits[j] > 0 for j, name in enumerate(classes)}
