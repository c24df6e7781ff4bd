import pytest

from colde_core.phantom import PhantomConfig, simulate


@pytest.fixture(scope="session")
def phantom_seq(tmp_path_factory):
    """A small phantom clip written once for the whole test session."""
    out = tmp_path_factory.mktemp("phantom") / "seq"
    cfg = PhantomConfig(seed=3, frames=30, width=160, height=128)
    summary = simulate(cfg, out, progress=False)
    return out, cfg, summary
