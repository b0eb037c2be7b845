"""Baselines scored by ``weights_tools.evaluate`` beside the PSNs.

(a) ``Retrieval``: part retrieval by assembly context. Every training pair (partial assembly,
    target part) is encoded with the bundle's own encoder (the PSNs' condition y); a query
    assembly is encoded the same way and the targets of the nearest training conditions
    (Euclidean in y) are returned, each placed at its ground-truth placement (its mesh is
    already in the shape frame). Synthesis retrieves iteratively.
(b) ``ShapeAE``: an IM-NET-style whole-shape baseline at 32^3: a small voxel autoencoder on
    whole shapes (union of the placed part grids, 2x2x2-pooled; a conv decoder, not IM-NET's
    implicit decoder) plus a latent GAN (``LatentGAN``, as IM-NET / Achlioptas et al.'s l-GAN):
    MLP generator and critic trained with WGAN-GP on the frozen AE's training-set latents, after
    the AE. Its budget is fixed work (``ShapeAEBudget``: AE epochs, then generator steps), so a
    slow or loaded machine trains it as far as a free one; the CPU time it took is recorded.
    Samples are generated latents, decoded and meshed by marching cubes.
(c) The training set itself is a reference row (no code here: evaluate samples training shapes).

Baseline weights are cached under ``runs/<category>/baselines/`` as safetensors + a JSON record
(sha256, config, training info), like ``diverse_parts.engine.weights.save_module``.
"""
from __future__ import annotations

import json
import os
import time
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

from diverse_parts.engine.meshing import MeshingError, grid_to_mesh
from diverse_parts.engine.models.pcn import prepare_volume
from diverse_parts.engine.weights import WeightsError, sha256_file, st_metadata

from .pairs import assembly_volumes, make_pairs

Mesh = tuple[np.ndarray, np.ndarray]


# ---- (a) part retrieval ----------------------------------------------------------------------

@dataclass
class Retrieved:
    part: int            # global part index in the dataset (a training part)
    label: str
    distance: float      # to the query condition y


class Retrieval:
    """Nearest training assembly context -> its target part, at its ground-truth placement."""

    def __init__(self, dataset, autoencoder: nn.Module, seed: int = 0,
                 max_per_shape: int | None = None, batch: int = 64):
        self.ds = dataset
        self.ae = autoencoder
        pairs = make_pairs(dataset, "train", seed, max_per_shape=max_per_shape)
        ys = []
        with torch.no_grad():
            for i in range(0, len(pairs), batch):
                vol = assembly_volumes(dataset, pairs, np.arange(i, min(i + batch, len(pairs))))
                ys.append(self.ae.encode(prepare_volume(vol)))
        self.y = torch.cat(ys)
        self.target = pairs.target_part

    @torch.no_grad()
    def query(self, assembly_grid: np.ndarray, n: int, exclude_labels: set[str] = frozenset()
              ) -> list[Retrieved]:
        """The ``n`` nearest distinct target parts (labels in ``exclude_labels`` skipped unless
        nothing else is left)."""
        y = self.ae.encode(prepare_volume(assembly_grid))
        d = torch.cdist(y, self.y)[0].numpy()
        out, seen = [], set()
        for allow_excluded in (False, True):
            for k in np.argsort(d, kind="stable"):
                p = int(self.target[k])
                label = self.ds.label_name(p)
                if p in seen or (label in exclude_labels and not allow_excluded):
                    continue
                seen.add(p)
                out.append(Retrieved(p, label, float(d[k])))
                if len(out) == n:
                    return out
        return out

    def synthesize(self, n_parts: int, seed: int) -> list[int]:
        """A shape of ``n_parts`` training parts: a random training part of the first label,
        then the retrieved part for the growing assembly, one at a time."""
        rng = np.random.default_rng(seed)
        first = self.ds.labels[0]
        starts = [p for p in self.ds.split_parts("train") if self.ds.label_name(p) == first]
        parts = [int(rng.choice(starts))]
        grid = self.ds.placed_grids(parts[0]).copy()
        while len(parts) < n_parts:
            have = {self.ds.label_name(p) for p in parts}
            nxt = self.query(grid, 1, exclude_labels=have)[0].part
            parts.append(nxt)
            grid |= self.ds.placed_grids(nxt)
        return parts


# ---- (b) whole-shape voxel autoencoder + latent GAN -----------------------------------------

@dataclass
class ShapeAEConfig:
    res: int = 32
    channels: tuple = (16, 32, 64, 128)
    latent_dim: int = 64
    noise_dim: int = 64          # latent GAN: generator input
    gan_hidden: int = 256        # latent GAN: width of the generator's and critic's 2 hidden layers

    def to_dict(self) -> dict:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "ShapeAEConfig":
        d = dict(d)
        d["channels"] = tuple(d.get("channels", cls.channels))
        return cls(**d)


class LatentGAN(nn.Module):
    """l-GAN on AE latents. Generator: noise -> hidden -> hidden -> latent, tanh, then mapped to
    the training latents' per-dimension range (``center +- halfwidth``, the observed min..max
    widened by 10 %); critic: latent (normalised to that range) -> hidden -> hidden -> 1.
    No batch norm or dropout, so sampling is a pure function of the noise."""

    def __init__(self, latent_dim: int, noise_dim: int = 64, hidden: int = 256):
        super().__init__()
        self.noise_dim = noise_dim
        self.generator = nn.Sequential(
            nn.Linear(noise_dim, hidden), nn.LeakyReLU(0.2),
            nn.Linear(hidden, hidden), nn.LeakyReLU(0.2),
            nn.Linear(hidden, latent_dim), nn.Tanh())
        self.critic = nn.Sequential(
            nn.Linear(latent_dim, hidden), nn.LeakyReLU(0.2),
            nn.Linear(hidden, hidden), nn.LeakyReLU(0.2),
            nn.Linear(hidden, 1))
        self.register_buffer("center", torch.zeros(latent_dim))
        self.register_buffer("halfwidth", torch.ones(latent_dim))

    @torch.no_grad()
    def set_range(self, z: torch.Tensor, margin: float = 1.1) -> None:
        lo, hi = z.min(0).values, z.max(0).values
        self.center.copy_((lo + hi) / 2)
        self.halfwidth.copy_(((hi - lo) / 2 * margin).clamp(min=1e-3))

    def normalise(self, z: torch.Tensor) -> torch.Tensor:
        return (z - self.center) / self.halfwidth

    def generate(self, noise: torch.Tensor) -> torch.Tensor:
        """Generated latents in the normalised space (each dimension in (-1, 1))."""
        return self.generator(noise)

    @torch.no_grad()
    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        noise = torch.randn(n, self.noise_dim, generator=generator)
        return self.center + self.halfwidth * self.generate(noise)


@dataclass(frozen=True)
class ShapeAEBudget:
    """The whole-shape baseline's training budget, as work rather than time. A budget of CPU
    seconds still moved with the machine: 360 s bought 145-161 AE epochs on one session's cores
    and 83-86 on another's (sessions 43 and 50), and the baseline's COV with them (airplane 40
    against 19). The defaults are the better-trained of those runs, what 360 s bought session
    43's free core (about 250 s of AE epochs, then 110 s of generator steps; session 53's
    took 420-480 s for the epochs)."""
    epochs: int = 150
    gan_steps: int = 5000

    def __post_init__(self) -> None:
        for name in ("epochs", "gan_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} must be a positive whole number, not {v!r}")

    def describe(self) -> str:
        return f"{self.epochs} AE epochs, {self.gan_steps} generator steps"


def cpu_clock() -> float:
    """CPU seconds of this process: what a training step cost, whatever else the machine ran."""
    return time.process_time()


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch on ``n`` threads meanwhile (a context or a decorator); the caller's count after."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def train_latent_gan(gan: LatentGAN, z: torch.Tensor, steps: int, seed: int = 0,
                     batch: int = 64, lr: float = 5e-4, n_critic: int = 5, gp_weight: float = 10.0,
                     log=print) -> dict:
    """WGAN-GP (Gulrajani et al.) on the latents ``z`` (fixed: the AE is frozen) for ``steps``
    generator steps (at least one), ``n_critic`` critic steps before each. Real batches are drawn
    with replacement, so a dataset smaller than ``batch`` is fine. Sets ``gan``'s range from
    ``z`` first."""
    gan.set_range(z)
    real_all = gan.normalise(z.detach())
    gen = torch.Generator().manual_seed(seed + 1)
    opt_g = torch.optim.Adam(gan.generator.parameters(), lr=lr, betas=(0.5, 0.9))
    opt_c = torch.optim.Adam(gan.critic.parameters(), lr=lr, betas=(0.5, 0.9))
    gan.train()

    def critic_loss():
        real = real_all[torch.randint(len(real_all), (batch,), generator=gen)]
        with torch.no_grad():
            fake = gan.generate(torch.randn(batch, gan.noise_dim, generator=gen))
        a = torch.rand(batch, 1, generator=gen)
        mix = (a * real + (1 - a) * fake).requires_grad_(True)
        grad, = torch.autograd.grad(gan.critic(mix).sum(), mix, create_graph=True)
        w = gan.critic(real).mean() - gan.critic(fake).mean()
        return -w + gp_weight * ((grad.norm(dim=1) - 1) ** 2).mean(), w

    t0, c0, done, critic_steps = time.perf_counter(), cpu_clock(), 0, 0
    first = last = w_est = float("nan")
    while done < max(1, steps):
        for _ in range(n_critic):
            lc, w = critic_loss()
            opt_c.zero_grad()
            lc.backward()
            opt_c.step()
            critic_steps += 1
            last, w_est = float(lc.detach()), float(w.detach())
            if critic_steps == 1:
                first = last
        for p in gan.critic.parameters():
            p.requires_grad_(False)
        lg = -gan.critic(gan.generate(torch.randn(batch, gan.noise_dim, generator=gen))).mean()
        opt_g.zero_grad()
        lg.backward()
        opt_g.step()
        for p in gan.critic.parameters():
            p.requires_grad_(True)
        done += 1
        if done % 500 == 0:
            log(f"latent GAN step {done}: critic loss {last:.4f}, W estimate {w_est:.4f} "
                f"({time.perf_counter() - t0:.0f} s)")
    gan.eval()
    return {"gan_lr": lr, "gan_batch": batch, "gan_n_critic": n_critic, "gan_gp_weight": gp_weight,
            "gan_steps": done, "gan_critic_steps": critic_steps,
            "gan_seconds": time.perf_counter() - t0, "gan_cpu_seconds": cpu_clock() - c0,
            "gan_critic_loss_first": first,
            "gan_critic_loss_last": last, "gan_wasserstein_estimate": w_est}


class ShapeAE(nn.Module):
    """32^3 -> 2^3 conv encoder (k4 s2), FC latent; mirrored decoder; ``gan``: the latent GAN
    that ``sample`` draws latents from."""

    def __init__(self, cfg: ShapeAEConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ShapeAEConfig()
        n = len(cfg.channels)
        self.bottom = cfg.res >> n
        flat = cfg.channels[-1] * self.bottom ** 3
        enc, cin = [], 1
        for c in cfg.channels:
            enc += [nn.Conv3d(cin, c, 4, 2, 1), nn.LeakyReLU(0.2)]
            cin = c
        self.encoder = nn.Sequential(*enc, nn.Flatten(), nn.Linear(flat, cfg.latent_dim))
        self.dec_fc = nn.Sequential(nn.Linear(cfg.latent_dim, flat), nn.LeakyReLU(0.2))
        chans = list(cfg.channels[::-1]) + [1]
        dec = []
        for i in range(n):
            dec.append(nn.ConvTranspose3d(chans[i], chans[i + 1], 4, 2, 1))
            if i < n - 1:
                dec.append(nn.LeakyReLU(0.2))
        self.decoder = nn.Sequential(*dec)
        self.gan = LatentGAN(cfg.latent_dim, cfg.noise_dim, cfg.gan_hidden)

    def encode(self, vol: torch.Tensor) -> torch.Tensor:
        return self.encoder(vol)

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        c = self.cfg.channels[-1]
        return self.decoder(self.dec_fc(z).view(-1, c, self.bottom, self.bottom, self.bottom))

    @torch.no_grad()
    def sample(self, n: int, generator: torch.Generator) -> torch.Tensor:
        """``n`` latents from the latent GAN (deterministic for a seeded ``generator``)."""
        return self.gan.sample(n, generator)


def shape_volumes(dataset, shapes: np.ndarray, res: int = 32) -> torch.Tensor:
    """Whole shapes (union of their placed part grids), pooled to ``res``: [S, 1, r, r, r]."""
    out = []
    for s in shapes:
        grids = dataset.placed_grids(np.asarray(list(dataset.parts_of_shape(int(s)))))
        out.append(prepare_volume(grids.any(0), res))
    return torch.cat(out)


@torch_threads(1)
def train_shape_ae(dataset, budget: ShapeAEBudget | None = None, seed: int = 0, batch: int = 32,
                   lr: float = 1e-3, cfg: ShapeAEConfig | None = None, log=print
                   ) -> tuple[ShapeAE, dict]:
    """Train the AE for ``budget.epochs`` epochs, then the latent GAN on the frozen AE's
    training latents for ``budget.gan_steps`` generator steps. torch runs on one thread
    meanwhile: its CPU kernels round differently by thread count, so one thread keeps the
    trained model independent of the cores and of the load (the record keeps the CPU seconds
    it took)."""
    budget = budget or ShapeAEBudget()
    torch.manual_seed(seed)
    model = ShapeAE(cfg)
    vols = shape_volumes(dataset, dataset.train_shapes, model.cfg.res)
    ae_params = [p for n, p in model.named_parameters() if not n.startswith("gan.")]
    opt = torch.optim.Adam(ae_params, lr=lr)
    gen = torch.Generator().manual_seed(seed)
    t_all = t0 = time.perf_counter()
    c0 = cpu_clock()
    epochs, loss = 0, float("nan")
    while epochs < budget.epochs:
        perm = torch.randperm(len(vols), generator=gen)
        total = 0.0
        for i in range(0, len(vols), batch):
            x = vols[perm[i:i + batch]]
            l = F.binary_cross_entropy_with_logits(model.decode(model.encode(x)), x)
            opt.zero_grad()
            l.backward()
            opt.step()
            total += float(l.detach()) * len(x)
        epochs += 1
        loss = total / len(vols)
        if epochs % 10 == 0:
            log(f"shape AE epoch {epochs}: bce {loss:.4f} ({time.perf_counter() - t0:.0f} s)")
    model.eval()
    with torch.no_grad():
        z = torch.cat([model.encode(vols[i:i + 128]) for i in range(0, len(vols), 128)])
        recon = torch.sigmoid(model.decode(z[:128])) >= 0.5
        tgt = vols[:128] >= 0.5
        iou = ((recon & tgt).flatten(1).sum(1) / (recon | tgt).flatten(1).sum(1).clamp(min=1))
    ae_seconds, ae_cpu_seconds = time.perf_counter() - t0, cpu_clock() - c0
    for p in ae_params:
        p.requires_grad_(False)
    gan_info = train_latent_gan(model.gan, z, budget.gan_steps, seed=seed, log=log)
    for p in ae_params:
        p.requires_grad_(True)
    model.eval()
    c, g = model.cfg, gan_info
    latent_model = (
        f"latent GAN (WGAN-GP, {g['gan_n_critic']} critic steps per generator step, gradient "
        f"penalty {g['gan_gp_weight']:g}, Adam {g['gan_lr']:g}) on the frozen AE's training "
        f"latents: MLP generator {c.noise_dim}-d noise -> {c.gan_hidden} -> {c.gan_hidden} -> "
        f"{c.latent_dim} (tanh, scaled to the latents' per-dim range), MLP critic "
        f"{c.latent_dim} -> {c.gan_hidden} -> {c.gan_hidden} -> 1")
    info = {"epochs": epochs, "ae_seconds": ae_seconds, "ae_cpu_seconds": ae_cpu_seconds,
            "budget": asdict(budget), **gan_info, "seconds": time.perf_counter() - t_all,
            "train_bce": loss, "train_iou": float(iou.mean()), "shapes": int(len(vols)),
            "seed": seed, "latent_model": latent_model}
    return model, info


def save_baseline(directory: Path, name: str, model: nn.Module, cfg, info: dict) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    st = directory / f"{name}.safetensors"
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    save_file(tensors, str(st), metadata=st_metadata(name))
    rec = {"class": type(model).__name__, "config": cfg.to_dict(), "sha256": sha256_file(st),
           "extra": info}
    tmp = directory / f"{name}.json.tmp"
    tmp.write_text(json.dumps(rec, indent=2, sort_keys=True))
    os.replace(tmp, directory / f"{name}.json")


def load_shape_ae(directory: Path, name: str = "shape_ae") -> tuple[ShapeAE, dict]:
    rec_path, st = directory / f"{name}.json", directory / f"{name}.safetensors"
    if not rec_path.is_file() or not st.is_file():
        raise WeightsError(f"{directory}: no cached {name}")
    rec = json.loads(rec_path.read_text())
    if sha256_file(st) != rec.get("sha256"):
        raise WeightsError(f"{st}: sha256 mismatch")
    model = ShapeAE(ShapeAEConfig.from_dict(rec["config"]))
    try:
        model.load_state_dict(load_file(str(st)))
    except RuntimeError as exc:   # e.g. a cache from before the latent GAN (Gaussian buffers)
        raise WeightsError(f"{st}: does not match ShapeAE (an older cache; it will be retrained): "
                           f"{exc}") from exc
    return model.eval(), rec.get("extra", {})


@torch.no_grad()
def sample_shape_meshes(model: ShapeAE, n: int, seed: int, max_tries: int = 4
                        ) -> tuple[list[Mesh], int]:
    """``n`` decoded, marching-cubed shapes in [-0.5, 0.5]^3; a sample that decodes empty is
    redrawn (up to ``max_tries`` rounds). Returns (meshes, number of empty decodes)."""
    gen = torch.Generator().manual_seed(int(seed))
    meshes, empty = [], 0
    for _ in range(max_tries):
        z = model.sample(n - len(meshes), gen)
        occ = torch.sigmoid(model.decode(z))[:, 0].numpy()
        for o in occ:
            try:
                meshes.append(grid_to_mesh(o, (-0.5,) * 3, (0.5,) * 3, 0.5))
            except MeshingError:
                empty += 1
        if len(meshes) == n:
            break
    return meshes, empty
