"""DeepMEL in PyTorch, for `python -m deepmel_jax.bench train|infer --vs-torch` only: the same layers as
deepmel_jax.nets.model.DeepMEL (no LRN), NCHW channels_last, and a copy of a Flax params pytree into it.

Needs the optional `[bench]` extra (torch); nothing in the package imports this file but the benchmarks.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class TorchDeepMEL(nn.Module):
    """uint8 [B, H, W, 12] -> float32 [B, 3]: normalise, AlexNet conv1-5, SPP (PyTorch's adaptive bins, features
    ordered level by level as [n, n, C] like the JAX model), FC, FC, pose head in float32."""

    def __init__(
        self,
        conv_features=(96, 256, 384, 384, 256),
        fc_features=(4096, 4096),
        spp_levels=(5, 3, 2, 1),
        dropout_rate: float = 0.5,
    ):
        super().__init__()
        c1, c2, c3, c4, c5 = conv_features
        self.features = nn.Sequential(
            nn.Conv2d(12, c1, 11, stride=4, padding=2),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2),
            nn.Conv2d(c1, c2, 5, padding=2),
            nn.ReLU(inplace=True),
            nn.MaxPool2d(3, 2),
            nn.Conv2d(c2, c3, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c3, c4, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(c4, c5, 3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.pools = nn.ModuleList(nn.AdaptiveMaxPool2d(n) for n in spp_levels)
        layers, width = [], c5 * sum(n * n for n in spp_levels)
        for f in fc_features:
            layers += [nn.Linear(width, f), nn.ReLU(inplace=True), nn.Dropout(dropout_rate)]
            width = f
        self.fc = nn.Sequential(*layers)
        self.pose = nn.Linear(width, 3)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().mul_(1.0 / 255.0).sub_(0.5)
        x = self.features(x.contiguous(memory_format=torch.channels_last))
        x = torch.cat([p(x).permute(0, 2, 3, 1).flatten(1) for p in self.pools], dim=1)
        x = self.fc(x)
        return self.pose(x.float())


def from_flax(model, params) -> TorchDeepMEL:
    """A TorchDeepMEL of `model`'s widths holding the Flax `params` ({"params": ...}), channels_last."""
    net = TorchDeepMEL(
        tuple(model.conv_features), tuple(model.fc_features), tuple(model.spp_levels), model.dropout_rate
    )
    p = params["params"]
    convs = [m for m in net.features if isinstance(m, nn.Conv2d)]
    linears = [m for m in net.fc if isinstance(m, nn.Linear)] + [net.pose]
    names = [f"fc{i + 1}" for i in range(len(model.fc_features))] + ["pose"]
    with torch.no_grad():
        for i, conv in enumerate(convs):
            kernel = np.asarray(p[f"conv{i + 1}"]["kernel"])  # HWIO -> OIHW
            conv.weight.copy_(torch.from_numpy(np.ascontiguousarray(kernel.transpose(3, 2, 0, 1))))
            conv.bias.copy_(torch.from_numpy(np.array(p[f"conv{i + 1}"]["bias"])))
        for lin, name in zip(linears, names):
            lin.weight.copy_(torch.from_numpy(np.ascontiguousarray(np.asarray(p[name]["kernel"]).T)))
            lin.bias.copy_(torch.from_numpy(np.array(p[name]["bias"])))
    return net.to(memory_format=torch.channels_last)


def device() -> str:
    """ "cuda" where PyTorch sees a GPU (the twin then runs there, cuDNN autotuned), else "cpu"."""
    if torch.cuda.is_available():
        torch.backends.cudnn.benchmark = True
        return "cuda"
    return "cpu"


def peak_device_mb(dev: str) -> float | None:
    return torch.cuda.max_memory_allocated() / 2**20 if dev == "cuda" else None


def make_train_step(net: TorchDeepMEL, loss_weights, learning_rate: float = 1e-3, bf16: bool = False, dev: str = "cpu"):
    """`(images uint8 [B,H,W,12], labels [B,3]) -> loss`: one Adam step on pose_loss's weighted 0.5 d^T W d, on the
    device `dev` that net, images and labels are on."""
    opt = torch.optim.Adam(net.parameters(), lr=learning_rate)
    w = torch.tensor(loss_weights, dtype=torch.float32, device=dev)

    def step(images: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
        opt.zero_grad(set_to_none=True)
        with torch.autocast(dev, dtype=torch.bfloat16, enabled=bf16):
            pred = net(images)
        d = pred.float() - labels
        loss = (0.5 * (w * d * d).sum(dim=1)).mean()
        loss.backward()
        opt.step()
        return loss

    return step
