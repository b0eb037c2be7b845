"""The latent prior for initial parts: per-label Gaussian over codes, optionally joint with the
part's placement in its shape."""
import numpy as np
import pytest
import torch

from diverse_parts.engine.models.prior import LatentPrior, PriorConfig


def toy(n=4000, d=6, seed=0):
    """Codes whose first coordinate sets the part's height in the shape (t_z), as a seat's
    shape does not: t_z = 0.3 * (z0 - 0.5) + noise; scale spread lognormal."""
    g = torch.Generator().manual_seed(seed)
    z = 0.5 + 0.1 * torch.randn(n, d, generator=g)
    tz = 0.3 * (z[:, 0] - 0.5) + 0.05 * torch.randn(n, generator=g)
    t = torch.stack([torch.zeros(n), -0.03 + 0.02 * torch.randn(n, generator=g), tz], 1)
    s = torch.exp(np.log(0.4) + 0.1 * torch.randn(n, generator=g))
    return z, torch.zeros(n, dtype=torch.long), s, t


def test_placement_prior_draws_placements_at_their_real_spread():
    z, lab, s, t = toy()
    prior = LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True,
                                    temperature=0.5)).fit(z, lab, s, t)
    zs, labels, (ss, ts) = prior.sample_placed(4000, torch.Generator().manual_seed(1))
    assert zs.shape == (4000, 6) and labels.eq(0).all()
    # the code's noise is tempered (0.5), the placement's own conditional noise is not: the
    # height's spread is sqrt((0.3 * 0.1 * 0.5)^2 + 0.05^2) = 0.0522, not tempered to 0.026
    assert zs[:, 1].std() == pytest.approx(0.05, rel=0.1)
    assert ts[:, 2].std() == pytest.approx(0.0522, rel=0.1)
    assert ss.log().mean() == pytest.approx(np.log(0.4), abs=0.01)
    assert ss.log().std() == pytest.approx(0.1, rel=0.1)
    # and it follows the code: higher z0, higher part
    assert torch.corrcoef(torch.stack([zs[:, 0], ts[:, 2]]))[0, 1] > 0.2
    # every drawn box stays inside the shape box
    assert ((ts.abs() + ss[:, None] / 2) <= 0.5 + 1e-6).all()


def test_code_only_prior_samples_as_before_and_has_no_placement():
    z, lab, s, t = toy(500)
    prior = LatentPrior(PriorConfig(latent_dim=6, num_labels=1)).fit(z, lab)
    a = prior.sample(8, torch.Generator().manual_seed(3))
    b = prior.sample_placed(8, torch.Generator().manual_seed(3))
    assert torch.equal(a[0], b[0]) and b[2] is None
    with pytest.raises(ValueError, match="scale and translation"):
        LatentPrior(PriorConfig(latent_dim=6, num_labels=1, placement=True)).fit(z, lab)


def test_initial_parts_sit_where_the_placement_prior_puts_them(tmp_path):
    """A bundle whose prior models placement places initial parts at the drawn (s, t), not at
    the geometry-only head's regression."""
    import shutil

    from diverse_parts.engine import weights
    from diverse_parts.engine.session import Session

    src = Session("chair").bundle
    b = tmp_path / "chair"
    shutil.copytree(src, b)
    old = weights.load_module(b, "prior")
    d = old.config.latent_dim
    prior = LatentPrior(PriorConfig(latent_dim=d, num_labels=old.config.num_labels,
                                    placement=True))
    g = torch.Generator().manual_seed(0)
    z = (old.mean[0, :d] + 0.02 * torch.randn(200, d, generator=g)).clamp(0, 1)
    t = torch.tensor([0.0, -0.02, 0.21]) + 0.001 * torch.randn(200, 3, generator=g)
    s = torch.full((200,), 0.45)
    prior.fit(z, torch.zeros(200, dtype=torch.long), s, t)
    weights.save_module(b, "prior", prior, prior.config)
    man = weights._read_json(b / weights.MANIFEST)
    man.pop("models"), man.pop("files")
    weights.write_manifest(b, man)
    sess = Session("chair", weights_dir=tmp_path)
    parts = sess.initial_parts(3, seed=0, label="seat")
    for p in parts:
        assert p.scale == pytest.approx(0.45, rel=0.02)
        assert p.translation[2] == pytest.approx(0.21, abs=0.01)
