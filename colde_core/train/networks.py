"""The ColDE networks (paper Fig. 2a), built like monodepth2's.

A ResNet18 image encoder shared by a depth decoder (multi-scale sigmoid disparity) and a
normal decoder of the same design with three output channels; a separate 6-channel
ResNet18 PoseNet predicting axis-angle and translation. The encoders' state dicts use
torchvision's key names, so ImageNet weights load from a local file.
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from colde_core.train.geometry import pose_from_axis_angle

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, inplanes: int, planes: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(inplanes, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = None
        if stride != 1 or inplanes != planes:
            self.downsample = nn.Sequential(nn.Conv2d(inplanes, planes, 1, stride, bias=False), nn.BatchNorm2d(planes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        identity = x if self.downsample is None else self.downsample(x)
        return self.relu(out + identity)


class ResnetEncoder(nn.Module):
    """ResNet18 with torchvision's module names; returns the five feature maps.

    ``features[0]`` is the conv1 output (after bn1 and ReLU, 64 channels, 1/2 resolution):
    the paper's feature-similarity loss uses it.
    """

    num_ch_enc = (64, 64, 128, 256, 512)

    def __init__(self, num_input_images: int = 1) -> None:
        super().__init__()
        self.num_input_images = num_input_images
        self.conv1 = nn.Conv2d(3 * num_input_images, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = nn.Sequential(BasicBlock(64, 64), BasicBlock(64, 64))
        self.layer2 = nn.Sequential(BasicBlock(64, 128, 2), BasicBlock(128, 128))
        self.layer3 = nn.Sequential(BasicBlock(128, 256, 2), BasicBlock(256, 256))
        self.layer4 = nn.Sequential(BasicBlock(256, 512, 2), BasicBlock(512, 512))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN * num_input_images).view(1, -1, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD * num_input_images).view(1, -1, 1, 1), persistent=False)

    def forward(self, image: torch.Tensor) -> list[torch.Tensor]:
        """image: (B, 3 * num_input_images, H, W) RGB in [0, 1]."""
        x = (image - self.mean) / self.std
        f0 = self.relu(self.bn1(self.conv1(x)))
        f1 = self.layer1(self.maxpool(f0))
        f2 = self.layer2(f1)
        f3 = self.layer3(f2)
        f4 = self.layer4(f3)
        return [f0, f1, f2, f3, f4]

    def load_torchvision_weights(self, path: str | Path) -> None:
        """Load a torchvision ``resnet18`` state dict (e.g. ImageNet weights saved locally).

        For a multi-image encoder the first conv's weights are repeated and divided by the
        image count, as monodepth2 does.
        """
        state = torch.load(path, map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        state = {k: v for k, v in state.items() if not k.startswith("fc.")}
        if self.num_input_images > 1 and "conv1.weight" in state:
            state["conv1.weight"] = (
                torch.cat([state["conv1.weight"]] * self.num_input_images, 1) / self.num_input_images
            )
        missing, unexpected = self.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise ValueError(
                f"{path}: not a torchvision resnet18 state dict (missing {missing[:4]}, unexpected {unexpected[:4]})"
            )


class ConvBlock(nn.Module):
    """3x3 conv (reflection padded) + ELU, monodepth2's decoder unit."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.pad = nn.ReflectionPad2d(1)
        self.conv = nn.Conv2d(cin, cout, 3)
        self.act = nn.ELU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.act(self.conv(self.pad(x)))


class Decoder(nn.Module):
    """monodepth2's depth decoder with skip connections; ``out_channels`` per scale."""

    num_ch_dec = (16, 32, 64, 128, 256)

    def __init__(
        self, out_channels: int, scales: tuple[int, ...] = (0, 1, 2, 3), num_ch_enc=ResnetEncoder.num_ch_enc
    ) -> None:
        super().__init__()
        self.scales = scales
        self.upconv0 = nn.ModuleList()
        self.upconv1 = nn.ModuleList()
        for i in range(4, -1, -1):
            cin = num_ch_enc[-1] if i == 4 else self.num_ch_dec[i + 1]
            self.upconv0.append(ConvBlock(cin, self.num_ch_dec[i]))
            cin = self.num_ch_dec[i] + (num_ch_enc[i - 1] if i > 0 else 0)
            self.upconv1.append(ConvBlock(cin, self.num_ch_dec[i]))
        self.outconv = nn.ModuleDict(
            {
                str(s): nn.Sequential(nn.ReflectionPad2d(1), nn.Conv2d(self.num_ch_dec[s], out_channels, 3))
                for s in scales
            }
        )

    def forward(self, features: list[torch.Tensor]) -> dict[int, torch.Tensor]:
        """Raw outputs per scale s, (B, out_channels, H / 2^s, W / 2^s)."""
        outputs = {}
        x = features[-1]
        for k, i in enumerate(range(4, -1, -1)):
            x = self.upconv0[k](x)
            x = F.interpolate(x, scale_factor=2, mode="nearest")
            if i > 0:
                x = torch.cat([x, features[i - 1]], 1)
            x = self.upconv1[k](x)
            if i in self.scales:
                outputs[i] = self.outconv[str(i)](x)
        return outputs


def disp_to_depth(disp: torch.Tensor, min_depth: float, max_depth: float) -> torch.Tensor:
    """monodepth2's mapping of a sigmoid disparity in [0, 1] to depth in [min_depth, max_depth]."""
    min_disp, max_disp = 1.0 / max_depth, 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disp)


class DepthNormalNet(nn.Module):
    """Shared encoder, depth decoder and normal decoder."""

    def __init__(
        self, min_depth: float = 0.1, max_depth: float = 100.0, scales: tuple[int, ...] = (0, 1, 2, 3)
    ) -> None:
        super().__init__()
        self.min_depth, self.max_depth, self.scales = min_depth, max_depth, scales
        self.encoder = ResnetEncoder(1)
        self.depth_decoder = Decoder(1, scales)
        self.normal_decoder = Decoder(3, scales)

    def forward(self, image: torch.Tensor, with_normals: bool = True):
        """image (B, 3, H, W) in [0, 1] -> (depths {s: (B,1,h,w)}, normals {s: (B,3,h,w)} or None, features)."""
        features = self.encoder(image)
        # .float(): under bf16 autocast the convolutions run in bfloat16, the outputs do not
        depths = {
            s: disp_to_depth(torch.sigmoid(d.float()), self.min_depth, self.max_depth)
            for s, d in self.depth_decoder(features).items()
        }
        normals = None
        if with_normals:
            normals = {s: unit_normals(n.float()) for s, n in self.normal_decoder(features).items()}
        return depths, normals, features


def unit_normals(raw: torch.Tensor) -> torch.Tensor:
    """(B, 3, H, W) -> unit vectors; where the raw output is (nearly) zero, the normal facing
    the camera (0, 0, -1), so that no pixel ever has a zero-length normal."""
    norm = raw.norm(dim=1, keepdim=True)
    facing = torch.zeros_like(raw)
    facing[:, 2] = -1.0
    return torch.where(norm > 1e-6, raw / norm.clamp_min(1e-6), facing)


class PoseNet(nn.Module):
    """A 6-channel ResNet18 and monodepth2's pose decoder: ``T_b_a`` for an image pair (a, b)."""

    def __init__(self) -> None:
        super().__init__()
        self.encoder = ResnetEncoder(2)
        self.squeeze = nn.Conv2d(512, 256, 1)
        self.pose0 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose1 = nn.Conv2d(256, 256, 3, 1, 1)
        self.pose2 = nn.Conv2d(256, 6, 1)
        self.relu = nn.ReLU()

    def forward(self, image_a: torch.Tensor, image_b: torch.Tensor) -> torch.Tensor:
        """(B, 3, H, W) each -> (B, 4, 4) mapping points in camera a's frame into camera b's."""
        f = self.encoder(torch.cat([image_a, image_b], 1))[-1]
        x = self.relu(self.squeeze(f))
        x = self.relu(self.pose0(x))
        x = self.relu(self.pose1(x))
        x = 0.01 * self.pose2(x).float().mean(dim=(2, 3))
        return pose_from_axis_angle(x[:, :3], x[:, 3:])
