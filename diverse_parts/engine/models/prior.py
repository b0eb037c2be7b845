"""A per-label Gaussian over part latents: where initial parts are sampled from.

Fitted on the training parts' encoder codes (mean and a Cholesky factor of the covariance per
label, plus label frequencies), so ``initial_parts`` draws new parts from the learned latent
space rather than copying training parts.

With ``placement``, the Gaussian is joint over the code and the part's placement in its shape
(log s, t): an initial part's placement is then drawn with it, from the placement's
distribution given the code, instead of being regressed from the part alone. A seat alone does
not say how high the chair puts it; regressing it gave every synthesized chair a seat near the
mean height (session 9: seat-centre height spread 0.06 against the test chairs' 0.15).

With ``components`` > 1, each label's Gaussian is a mixture of that many with one shared
("tied") covariance: k-means centres of the training rows plus the covariance within the
clusters. A label's codes are not one blob (round and square seats, bodies of several guitar
families), and a single Gaussian had to be drawn at a temperature below 1 to stay out of the
space between them, which left initial parts less varied than real ones (session 16: guitar
body widths spread 0.040 against the test bodies' 0.060). The mixture is drawn at temperature
1: its total covariance is the data's, and its samples stay near real clusters.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn

from .config import ConfigBase, check_share

Nearest = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass
class PriorConfig(ConfigBase):
    latent_dim: int = 128
    num_labels: int = 4
    temperature: float = 0.8  # < 1 keeps samples nearer the typical part (the code's noise only)
    placement: bool = False  # also model (log s, tx, ty, tz) jointly with the code
    components: int = 1  # mixture centres per label, sharing one covariance (1: one Gaussian)
    # each drawn code moves this share of the way to the nearest real part code of its label
    # (the bundle's part bank; 0: as drawn), and a placement prior then draws the placement
    # given the moved code: drawn bodies lie off the real ones (session 39: guitars grown from
    # real training bodies score 2.6 points of COV more than from drawn ones)
    bank_pull: float = 0.0
    # a drawn code whose decoded part the bundle's part bank finds like no real part of its
    # label is drawn again (same label), up to this many times (0: kept as drawn): 44 % of the
    # guitar's drawn bodies lie past the distance 95 % of held-out real bodies keep (session 40)
    redraw_unlike: int = 0
    # > 0: a kernel prior. Each label keeps up to this many of its training rows (code and
    # placement) as its centres, drawn alike, and adds noise of the within-cluster covariance
    # (of ``components`` k-means clusters) times ``bandwidth`` on every dimension; ``temperature``
    # is not used. Fitted centres drew the guitar's bodies unlike real ones: grown from real
    # bodies decoded from their own codes, at their true placements, the guitar's cDDPM scores
    # COV 53.4 against 49.2 from the mixture (session 40).
    rows: int = 0
    bandwidth: float = 0.0

    def __post_init__(self) -> None:
        check_share("bank_pull", self.bank_pull)
        r = self.rows
        if isinstance(r, bool) or not isinstance(r, int) or r < 0:
            raise ValueError(f"rows must be a non-negative count, not {r!r}")
        h = self.bandwidth
        if isinstance(h, bool) or not isinstance(h, (int, float)) or h < 0:
            raise ValueError(f"bandwidth must be a non-negative number, not {h!r}")
        r = self.redraw_unlike
        if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r <= 100:
            raise ValueError(f"redraw_unlike must be a count of draws from 0 to 100, not {r!r}")

    @property
    def dim(self) -> int:
        return self.latent_dim + (4 if self.placement else 0)


class LatentPrior(nn.Module):
    def __init__(self, config: PriorConfig | None = None):
        super().__init__()
        self.config = c = config or PriorConfig()
        self.register_buffer("mean", torch.full((c.num_labels, c.dim), 0.5))
        self.register_buffer("chol", torch.eye(c.dim).repeat(c.num_labels, 1, 1) * 0.01)
        self.register_buffer("weight", torch.full((c.num_labels,), 1.0 / c.num_labels))
        if c.rows > 0:  # the kept rows: codes as bytes (a latent lies in (0, 1); 1/255 steps
            # change a decoded part far less than the codes' spread), so that a kernel over
            # 400 rows per label keeps a bundle under its size limit; placements as floats
            self.register_buffer("row_codes", torch.zeros(c.num_labels, c.rows, c.latent_dim,
                                                          dtype=torch.uint8))
            self.register_buffer("row_places", torch.zeros(c.num_labels, c.rows,
                                                           c.dim - c.latent_dim))
            self.register_buffer("centre_weight", torch.full((c.num_labels, c.rows), 1.0 / c.rows))
        elif c.components > 1:  # offsets of the centres from each label's mean, and weights
            self.register_buffer("centres", torch.zeros(c.num_labels, c.components, c.dim))
            self.register_buffer("centre_weight",
                                 torch.full((c.num_labels, c.components), 1.0 / c.components))

    def kernel_row(self, labels: torch.Tensor, pick: torch.Tensor) -> torch.Tensor:
        """[n, dim] the kept training rows ``pick`` of ``labels`` (a kernel prior's centres)."""
        return torch.cat([self.row_codes[labels, pick].float() / 255.0,
                          self.row_places[labels, pick]], 1)

    @property
    def centred(self) -> bool:
        """Draws around centres (a mixture's or a kernel prior's rows), not one mean."""
        return self.config.rows > 0 or self.config.components > 1

    @torch.no_grad()
    def fit(self, z: torch.Tensor, labels: torch.Tensor, scale: torch.Tensor | None = None,
            translation: torch.Tensor | None = None) -> "LatentPrior":
        """Fit on codes ``z [n, D]`` with ``labels [n]`` (and, with ``placement``, each part's
        ``scale [n]`` and ``translation [n, 3]`` in its shape)."""
        c = self.config
        if c.placement:
            if scale is None or translation is None:
                raise ValueError("a placement prior needs the parts' scale and translation")
            z = torch.cat([z, scale.reshape(-1, 1).log(), translation.reshape(-1, 3)], 1)
        dim = z.shape[1]
        for k in range(c.num_labels):
            zk = z[labels == k].double()
            if len(zk) == 0:
                self.weight[k] = 0.0
                continue
            self.mean[k] = zk.mean(0).float()
            resid, centred = zk, 1  # rows, and the degrees of freedom their centring took
            if c.components > 1:
                centres, assign = _kmeans(zk, c.components, seed=k)
                kk = len(centres)  # fewer than asked when the label has fewer rows
                if c.rows == 0:  # a kernel prior keeps only their spread (below)
                    self.centres[k] = 0.0
                    self.centres[k, :kk] = (centres - zk.mean(0)).float()
                    self.centre_weight[k] = torch.bincount(
                        assign, minlength=c.components).double().div(len(zk)).float()
                # the covariance within the clusters, pooled (centred per cluster): n - k
                # degrees of freedom
                resid, centred = zk - centres[assign] + zk.mean(0), kk
            cov = (torch.cov(resid.T, correction=min(centred, len(zk) - 1)) if len(zk) > 1
                   else torch.zeros(dim, dim, dtype=zk.dtype))
            if c.rows > 0:  # the rows themselves are the centres (a seeded subset if too many)
                keep = (torch.randperm(len(zk), generator=torch.Generator().manual_seed(k))
                        [:c.rows].sort().values if len(zk) > c.rows else torch.arange(len(zk)))
                d = c.latent_dim
                self.row_codes[k] = 0
                self.row_codes[k, :len(keep)] = (zk[keep, :d].clamp(0, 1) * 255).round().to(
                    torch.uint8)
                self.row_places[k] = 0.0
                self.row_places[k, :len(keep)] = zk[keep, d:].float()
                self.centre_weight[k] = 0.0
                self.centre_weight[k, :len(keep)] = 1.0 / len(keep)
            # jitter keeps the factor defined; far smaller on the placement dims, where real
            # spreads are small (a chair's seat is centred in x to 0.004)
            jitter = torch.full((dim,), 1e-4, dtype=cov.dtype)
            jitter[c.latent_dim:] = 1e-6
            cov = cov + torch.diag(jitter)
            self.chol[k] = torch.linalg.cholesky(cov).float()
            self.weight[k] = float(len(zk)) / len(z)
        return self

    @torch.no_grad()
    def sample(self, n: int, generator: torch.Generator, label: int | None = None,
               nearest: Nearest | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """``n`` latents [n, D] and their labels [n] (drawn by frequency unless given)."""
        z, labels, _ = self.sample_placed(n, generator, label, nearest)
        return z, labels

    @torch.no_grad()
    def sample_placed(self, n: int, generator: torch.Generator, label: int | None = None,
                      nearest: Nearest | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, tuple | None]:
        """Latents, labels and, with ``placement``, their placements ``(s [n], t [n, 3])`` (else
        None). The temperature scales the code's noise only: the placement is drawn from its
        full conditional spread given the code (the Cholesky factor's lower rows).

        ``nearest(z [n, latent_dim], labels [n]) -> [n, latent_dim]``: the nearest real code of
        each label, which ``bank_pull`` moves the drawn codes towards (ignored at 0)."""
        c = self.config
        if label is None:
            labels = torch.multinomial(self.weight, n, replacement=True, generator=generator)
        else:
            labels = torch.full((n,), int(label), dtype=torch.long)
        eps = torch.randn(n, c.dim, generator=generator)
        if c.rows > 0:
            eps *= c.bandwidth
        else:
            eps[:, :c.latent_dim] *= c.temperature
        offset = torch.zeros(n, c.dim)
        if self.centred:
            pick = torch.multinomial(self.centre_weight[labels], 1, generator=generator)[:, 0]
            offset = (self.kernel_row(labels, pick) - self.mean[labels] if c.rows > 0
                      else self.centres[labels, pick])
        chol = self.chol[labels]
        if nearest is not None and c.bank_pull > 0:
            eps = self._pulled(eps, self.mean[labels] + offset, chol, labels, nearest)
        # summed in this order so that draws without a pull stay bit-identical to before it
        x = self.mean[labels] + torch.einsum("nij,nj->ni", chol, eps) + offset
        z = x[:, :c.latent_dim].clamp(0.0, 1.0)
        if not c.placement:
            return z, labels, None
        s = x[:, c.latent_dim].exp().clamp(0.02, 1.0)
        # t is left as drawn: what keeps a part inside the shape box is its own extent, which
        # only the decoded part shows (Session.initial_parts moves it in then). Clamping the
        # cube of side s instead lifted 73 % of the airplane bodies, long and flat, by 0.014 on
        # average (their real heights sit outside that cube), and the wings and tails the PSNs
        # grow on a lifted body lean to one family.
        return z, labels, (s, x[:, c.latent_dim + 1:])

    def _pulled(self, eps: torch.Tensor, centre: torch.Tensor, chol: torch.Tensor,
                labels: torch.Tensor, nearest: Nearest) -> torch.Tensor:
        """The code noise that puts each drawn code ``bank_pull`` of the way to its nearest
        real code; the placement noise is kept, so the placement is drawn from its conditional
        given the moved code (the factor is lower-triangular: the code rows see code noise
        only)."""
        d = self.config.latent_dim
        code = centre[:, :d] + torch.einsum("nij,nj->ni", chol[:, :d, :d], eps[:, :d])
        target = nearest(code.clamp(0.0, 1.0), labels).to(code.dtype)
        moved = code + self.config.bank_pull * (target - code)
        out = eps.clone()
        out[:, :d] = torch.linalg.solve_triangular(
            chol[:, :d, :d], (moved - centre[:, :d]).unsqueeze(-1), upper=False).squeeze(-1)
        return out


def _kmeans(x: torch.Tensor, k: int, seed: int, iters: int = 50
            ) -> tuple[torch.Tensor, torch.Tensor]:
    """(centres [k', D], assignment [n]) of Lloyd's k-means on rows ``x``, k-means++ seeded;
    k' = min(k, n) and a centre that loses all its rows keeps its last position."""
    gen = torch.Generator().manual_seed(int(seed))
    n = len(x)
    k = min(k, n)
    centres = x[torch.randint(n, (1,), generator=gen)]
    while len(centres) < k:  # k-means++: the next centre far from those chosen
        d = torch.cdist(x, centres).min(1).values ** 2
        nxt = torch.multinomial(d / d.sum() if d.sum() > 0 else torch.ones(n) / n, 1,
                                generator=gen)
        centres = torch.cat([centres, x[nxt]])
    for _ in range(iters):
        assign = torch.cdist(x, centres).argmin(1)
        new = centres.clone()
        for j in range(k):
            rows = x[assign == j]
            if len(rows):
                new[j] = rows.mean(0)
        if torch.equal(new, centres):
            break
        centres = new
    return centres, torch.cdist(x, centres).argmin(1)
