import pytest

torch = pytest.importorskip("torch")

from colde_core.train.config import load_config
from colde_core.train.networks import DepthNormalNet, PoseNet, ResnetEncoder


def torchvision_resnet18_keys():
    """The state-dict keys of torchvision.models.resnet18 (without fc), written out by name."""
    bn = ("weight", "bias", "running_mean", "running_var", "num_batches_tracked")
    keys = {"conv1.weight", *(f"bn1.{b}" for b in bn)}
    for layer in range(1, 5):
        for block in range(2):
            p = f"layer{layer}.{block}"
            keys |= {
                f"{p}.conv1.weight",
                f"{p}.conv2.weight",
                *(f"{p}.bn1.{b}" for b in bn),
                *(f"{p}.bn2.{b}" for b in bn),
            }
            if layer > 1 and block == 0:
                keys |= {f"{p}.downsample.0.weight", *(f"{p}.downsample.1.{b}" for b in bn)}
    return keys


def test_encoder_uses_torchvision_key_names():
    assert set(ResnetEncoder().state_dict()) == torchvision_resnet18_keys()


def test_torchvision_weights_load_from_a_local_file(tmp_path):
    src = ResnetEncoder()
    state = dict(src.state_dict())
    state["fc.weight"], state["fc.bias"] = torch.zeros(1000, 512), torch.zeros(1000)  # as torchvision saves it
    torch.save(state, tmp_path / "resnet18.pth")
    enc = ResnetEncoder()
    enc.load_torchvision_weights(tmp_path / "resnet18.pth")
    assert torch.equal(enc.layer3[1].conv2.weight, src.layer3[1].conv2.weight)
    pose_enc = ResnetEncoder(2)
    pose_enc.load_torchvision_weights(tmp_path / "resnet18.pth")
    assert pose_enc.conv1.weight.shape == (64, 6, 7, 7)
    assert torch.allclose(pose_enc.conv1.weight[:, 3:], src.conv1.weight / 2)
    torch.save({"not": torch.zeros(1)}, tmp_path / "bad.pth")
    with pytest.raises(ValueError, match="not a torchvision resnet18 state dict"):
        enc.load_torchvision_weights(tmp_path / "bad.pth")


def test_depth_normal_and_pose_outputs_meet_the_contract():
    net = DepthNormalNet(min_depth=0.1, max_depth=100.0)
    x = torch.rand(2, 3, 64, 96)
    depths, normals, features = net(x)
    assert set(depths) == {0, 1, 2, 3} and depths[0].shape == (2, 1, 64, 96) and depths[3].shape == (2, 1, 8, 12)
    assert depths[0].min() >= 0.1 and depths[0].max() <= 100.0
    assert torch.allclose(normals[0].norm(dim=1), torch.ones(2, 64, 96), atol=1e-4)
    assert features[0].shape == (2, 64, 32, 48)  # conv1 output: the feature loss's 64 maps
    T = PoseNet()(x, torch.rand(2, 3, 64, 96))
    assert T.shape == (2, 4, 4)
    assert torch.allclose(T[:, 3], torch.tensor([0.0, 0, 0, 1]).expand(2, 4))
    R = T[:, :3, :3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3).expand(2, 3, 3), atol=1e-5)


def test_config_defaults_are_the_papers_and_errors_are_clear(tmp_path):
    cfg = load_config()
    assert (cfg.height, cfg.width) == (224, 288) and cfg.loss.alpha == 0.85
    s1, s2, s3 = cfg.stages
    assert (
        s1.lambdas == (0.1, 0.1, 0.0, 0.0, 0.01)
        and s1.lr == 1e-4
        and s1.epochs == 20
        and "normal_decoder" not in s1.train
    )
    assert s2.train == ("normal_decoder",) and s2.lambdas[2:4] == (0.1, 0.5) and s2.epochs == 20
    assert s3.lr == 1e-5 and s3.lambdas == (0.1, 0.1, 0.005, 0.001, 0.01) and s3.epochs == 10
    assert load_config(overrides={"loss.specular_mask": False, "height": 64}).loss.specular_mask is False
    (tmp_path / "c.json").write_text('{"loss": {"alpah": 0.8}}')
    with pytest.raises(ValueError, match=r"config.*loss: unknown key\(s\) \['alpah'\]"):
        load_config(tmp_path / "c.json")
    with pytest.raises(ValueError, match="height must be a positive multiple of 32"):
        load_config(overrides={"height": 100})
    with pytest.raises(ValueError, match="unknown modules"):
        load_config(
            overrides={
                "stages": [{"name": "x", "epochs": 1, "lr": 1e-4, "lambdas": [0, 0, 0, 0, 0], "train": ["decoder"]}]
            }
        )
