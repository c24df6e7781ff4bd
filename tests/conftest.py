import pytest

from colde_core.phantom import PhantomConfig, simulate


@pytest.fixture(scope="session")
def phantom_seq(tmp_path_factory):
    """A small phantom clip written once for the whole test session."""
    out = tmp_path_factory.mktemp("phantom") / "seq"
    cfg = PhantomConfig(seed=3, frames=30, width=160, height=128)
    summary = simulate(cfg, out, progress=False)
    return out, cfg, summary


@pytest.fixture(scope="session")
def tiny_seq(tmp_path_factory):
    """A very small phantom clip for training tests (96 x 64, 8 frames)."""
    out = tmp_path_factory.mktemp("tiny") / "seq"
    simulate(PhantomConfig(seed=7, frames=8, width=96, height=64), out, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """An untrained model folder at 64 x 96 (exported through the real exporter)."""
    torch = pytest.importorskip("torch")
    from colde_core.train.export import export_model
    from colde_core.train.networks import DepthNormalNet, PoseNet

    torch.manual_seed(0)
    return export_model(
        DepthNormalNet().eval(),
        PoseNet().eval(),
        tmp_path_factory.mktemp("model") / "tiny",
        64,
        96,
        {"note": "untrained, for tests"},
    )
