"""What a model predicts for a batch or a sample: the one forward pass eval, viz and validation share."""

from __future__ import annotations


def forward(model, batch: dict, factors) -> torch.Tensor:  # noqa: F821
    """logits (B, n, H, W) of a device batch."""
    depth = {d: batch[f"depth_{d}"] for d in factors}  # {d: (B, N, fH/d, fW/d)}
    return model(batch["images"], depth, batch["inv_intrinsics"], batch["grid_from_cam"])


class Predictor:
    """{class: bool (H, W)} per sample from a checkpoint (logit > 0); the model is built once."""

    def __init__(self, ckpt: dict, dataset, gt, depth, device):
        from laptnet_cli.batches.reader import SampleReader
        from laptnet_cli.train.checkpoint import model_from_checkpoint

        self.classes = list(ckpt["classes"])
        self.factors = tuple(int(d) for d in ckpt["downsample"])
        self.device = device
        self.model = model_from_checkpoint(ckpt, device, channels_last=False)
        self.reader = SampleReader(dataset, gt.out, depth.out, self.classes, self.factors, depth.preprocessing, gt.grid)

    def __call__(self, token: str) -> dict:
        import torch

        from laptnet_cli.batches.collate import collate, to_device
        from laptnet_cli.eval.predict import forward

        batch = to_device(collate([self.reader.read(token)]), self.device, False)
        with torch.no_grad():
            logits = forward(self.model, batch, self.factors)[0].float().cpu().numpy()
        return {name: logits[j] > 0 for j, name in enumerate(self.classes)}
