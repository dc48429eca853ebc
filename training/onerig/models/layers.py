"""Building blocks of OMG (thesis 4.2): MLPs, MoE, LSTM core, clustering layers, discriminator.

Shapes: B batch, E experts, C clusters, L latent width.
"""
from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


class MLP3(nn.Module):
    """w3 ELU(w2 ELU(w1 x + b1) + b2) + b3 (thesis eq. 6), optional dropout between layers."""

    def __init__(self, n_in: int, n_hidden: int, n_out: int, dropout: float = 0.0):
        super().__init__()
        self.l1, self.l2, self.l3 = nn.Linear(n_in, n_hidden), nn.Linear(n_hidden, n_hidden), nn.Linear(n_hidden, n_out)
        self.drop = nn.Dropout(dropout)

    def forward(self, x):
        x = self.drop(F.elu(self.l1(x)))
        x = self.drop(F.elu(self.l2(x)))
        return self.l3(x)


class ExpertLinear(nn.Module):
    """E linear maps blended by gating weights a [B, E].

    forward computes sum_e a_e (W_e x + b_e): one [B, in] x [in, E*out] matmul, then a weighted
    sum over experts. blended() is the per-sample weight-blending form of the thesis (eq. 19),
    W(a) = sum_e a_e W_e, identical maths but a [B, in, out] tensor per call; kept for the test
    and the benchmark that compare them.
    """

    def __init__(self, experts: int, n_in: int, n_out: int):
        super().__init__()
        self.w = nn.Parameter(torch.empty(experts, n_in, n_out))
        self.b = nn.Parameter(torch.full((experts, n_out), 0.01))
        bound = 1 / math.sqrt(n_in)  # kaiming-uniform as in nn.Linear
        nn.init.uniform_(self.w, -bound, bound)

    def forward(self, x, a):
        if self.w.dim() == 3:  # the stored [E, in, out] parameter
            e, i, o = self.w.shape
            w = self.w.permute(1, 0, 2).reshape(i, e * o)
        else:  # already the [in, E*out] matrix: the fast training path (onerig.train.fast) lays
            # the parameter out once per batch instead of once per frame
            w, (e, o) = self.w, self.b.shape
        y = (x @ w).view(-1, e, o) + self.b  # [B, E, out]
        return (a[..., None] * y).sum(1)

    def blended(self, x, a):
        w = torch.einsum("be,eio->bio", a, self.w)
        return torch.bmm(x[:, None], w)[:, 0] + a @ self.b


class MoE(nn.Module):
    """Gating MLP on the local motion phase; main network of three expert-blended layers."""

    def __init__(self, n_phase: int, n_in: int, n_out: int, experts: int = 4, gate_hidden: int = 128,
                 hidden: int = 256, dropout: float = 0.0):
        super().__init__()
        self.gate = MLP3(n_phase, gate_hidden, experts)
        self.layers = nn.ModuleList([ExpertLinear(experts, n_in, hidden), ExpertLinear(experts, hidden, hidden),
                                     ExpertLinear(experts, hidden, n_out)])
        self.drop = nn.Dropout(dropout)
        self.blend_weights = False  # True: use the per-sample weight-blending form

    def forward(self, phase, x, state=None):
        a = torch.softmax(self.gate(phase), -1)  # [B, E]
        for k, layer in enumerate(self.layers):
            x = layer.blended(x, a) if self.blend_weights else layer(x, a)
            if k < 2:
                x = self.drop(F.elu(x))
        return x, a, state


class LSTMGen(nn.Module):
    """4-layer LSTM over frames; state (h, c) [layers, B, hidden] carried by the caller."""

    def __init__(self, n_phase: int, n_in: int, n_out: int, layers: int = 4, hidden: int = 256, dropout: float = 0.0):
        super().__init__()
        self.lstm = nn.LSTM(n_phase + n_in, hidden, num_layers=layers, dropout=dropout, batch_first=True)
        self.out = nn.Linear(hidden, n_out)
        self.layers, self.hidden = layers, hidden

    def initial_state(self, batch: int, like: torch.Tensor):
        z = like.new_zeros(self.layers, batch, self.hidden)
        return z, z.clone()

    def forward(self, phase, x, state=None):
        if state is None:
            state = self.initial_state(len(x), x)
        y, state = self.lstm(torch.cat([phase, x], -1)[:, None], state)
        # gating weights do not exist for an LSTM; a constant keeps the step's outputs uniform
        return self.out(y[:, 0]), torch.zeros_like(x[:, :1]), state  # zeros_like: batch stays dynamic in export


class RBFLayer(nn.Module):
    """Psi_c = exp(-(sigma_c |z - mu_c|)^2) (thesis eq. 11); ortho loss eq. 12."""

    def __init__(self, latent: int, clusters: int = 128):
        super().__init__()
        self.mu = nn.Parameter(torch.randn(clusters, latent) / math.sqrt(latent))
        self.log_sigma = nn.Parameter(torch.zeros(clusters))

    def forward(self, z):
        d = torch.cdist(z, self.mu)  # [B, C]
        psi = torch.exp(-(self.log_sigma.exp() * d) ** 2)
        if not self.training:  # a training loss only (and, as C x C x latent, most of the step's FLOPs)
            return psi, {}
        eye = torch.eye(len(self.mu), device=z.device)
        # float32 under autocast too (the bf16 training path): entries of mu mu^T - I near 0
        # would flip sign, and with them the gradient of |.|
        with torch.autocast(z.device.type, enabled=False):
            return psi, {"ortho": 0.1 * (self.mu @ self.mu.T - eye).abs().mean()}


class VAELayer(nn.Module):
    """mu, log-variance heads; reparameterised sample while training, the mean at evaluation;
    KL to N(0, 1) (thesis eqs. 13-15, sigma read as log-variance as eq. 15 implies)."""

    def __init__(self, latent: int, clusters: int = 128):
        super().__init__()
        self.mu, self.logvar = nn.Linear(latent, clusters), nn.Linear(latent, clusters)

    def forward(self, z):
        mu, lv = self.mu(z), self.logvar(z).clamp(-10, 10)
        if not self.training:
            return mu, {}
        mu, lv = mu.float(), lv.float()  # float32 under autocast too: the sample and the KL
        psi = mu + torch.exp(0.5 * lv) * torch.randn_like(mu)
        return psi, {"kl": (-0.5 * (1 + lv - mu ** 2 - lv.exp()).sum(-1)).mean()}


class DECLayer(nn.Module):
    """Student's t soft assignment q [B, C] (thesis eq. 16 with alpha, default 1 as in DEC);
    KL(p || q) to the sharpened target p = q^2 / f, normalised (held fixed per batch)."""

    def __init__(self, latent: int, clusters: int = 128, alpha: float = 1.0):
        super().__init__()
        self.mu = nn.Parameter(torch.randn(clusters, latent) / math.sqrt(latent))
        self.alpha = alpha

    def forward(self, z):
        q = (1 + torch.cdist(z, self.mu) ** 2 / self.alpha) ** (-(self.alpha + 1) / 2)
        q = q / q.sum(-1, keepdim=True)
        if not self.training:
            return q, {}
        with torch.no_grad():
            p = q ** 2 / q.sum(0, keepdim=True)
            p = p / p.sum(-1, keepdim=True)
        kl = (p * (torch.log(p.clamp_min(1e-12)) - torch.log(q.clamp_min(1e-12)))).sum(-1).mean()
        return q, {"kl": kl}


CLUSTERS = {"rbf": RBFLayer, "vae": VAELayer, "dec": DECLayer}


class Discriminator(nn.Module):
    """LSGAN temporal convolutional discriminator on pose windows [B, T, F] (thesis eqs. 7-10)."""

    def __init__(self, frames: int, features: int, channels: int = 8):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(1, channels, 3, padding=1), nn.MaxPool2d(2), nn.BatchNorm2d(channels),
            nn.Conv2d(channels, 2 * channels, 3, padding=1), nn.MaxPool2d(2), nn.BatchNorm2d(2 * channels),
            nn.Flatten())
        with torch.no_grad():
            n = self.net(torch.zeros(2, 1, frames, features)).shape[-1]
        self.out = nn.Linear(n, 1)

    def forward(self, x):
        return self.out(self.net(x[:, None]))[:, 0]
