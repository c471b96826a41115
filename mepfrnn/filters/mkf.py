"""The multiparticle Kalman filter (MKF) of Korkin et al. 2023 (arXiv 2303.07897).

Every particle is an extended Kalman filter with its own mean pose m and 3x3 covariance P; the
particles are weighted and resampled like PF particles (:mod:`mepfrnn.filters.particles`).

* Predict: ``m += u`` (the displacement dx, dy, dheading), ``P += Q`` with
  ``Q = diag(q_xy^2, q_xy^2, q_heading^2)``. The motion model is the identity plus the known
  displacement, so its Jacobian is I.
* Heading (``heading_from_motion``): after a non-zero step the direction atan2(dy, dx) is a
  direct measurement of the heading with std ``heading_std``: a scalar Kalman update with the
  wrapped innovation. It does not reweight (see the PF docs: it carries no position evidence).
* Range update: y (k,) the sorted measured distances, h(m) the sorted distances from the mean to
  its k nearest beacons b_i, H (k x 3) with rows ``((m_x - b_ix) / h_i, (m_y - b_iy) / h_i, 0)``,
  R = r^2 I with ``r = measurement_std``, innovation ``v = y - h(m)`` and
  ``S = H P H^T + R`` (k x k). The particle's weight is multiplied by N(v; 0, S) and
  ``m += K v``, ``P = (I - K H) P`` with ``K = P H^T S^-1``.

Because R is a multiple of the identity, the k x k algebra is done exactly through 3x3 matrices
(Woodbury and the matrix determinant lemma), elementwise over all particles, with no batched
LAPACK call (those cost milliseconds per step on a CPU for 10 000 tiny matrices):
``P+ = (P^-1 + H^T H / r^2)^-1``, ``K v = P+ H^T v / r^2``,
``v^T S^-1 v = (|v|^2 - (H^T v) . (K v)) / r^2`` and
``log det S = k log r^2 + log det P - log det P+``. P+ is symmetric by construction (only its
six distinct entries are stored) and positive definite as the inverse of a positive definite
matrix; ``Q`` keeps P away from singular.
"""

from __future__ import annotations

import math

import torch
from pydantic import Field

from mepfrnn.filters.beacon_grid import BeaconGrid
from mepfrnn.filters.particles import ParticleConfig, ParticleFilterBase, motion_heading
from mepfrnn.filters.registry import register_filter
from mepfrnn.geometry import wrap_angle_
from mepfrnn.ssm import RangeLikelihood, SimConfig
from mepfrnn.world import World

DEFAULT_PARTICLES = 50
#: Rows of the state: the mean pose, then P00, P01, P02, P11, P12, P22.
MEAN = slice(0, 3)
COV = slice(3, 9)
#: Variance of a heading uniform on the circle, the prior's heading variance.
UNIFORM_HEADING_VAR = math.pi**2 / 3


class MKFConfig(ParticleConfig):
    """MKF noise values (standard deviations) and the shared particle options."""

    measurement_std: float = Field(0.3, gt=0.0, description="r, range noise of the EKF update")
    process_std_xy: float = Field(0.02, gt=0.0, description="q_xy, position noise per step")
    process_std_heading: float = Field(0.02, gt=0.0, description="q_heading per step")
    heading_std: float = Field(0.05, gt=0.0, description="noise of the motion-direction heading")
    prior_std_xy: float = Field(
        1.0, gt=0.0, description="position std of each EKF at an unknown start"
    )


class MultiparticleKalmanFilter(ParticleFilterBase):
    """MKF: K weighted EKFs per trajectory, vectorised over trajectories and particles."""

    kind = "mkf"
    state_rows = 9
    grid: BeaconGrid

    def __init__(
        self,
        world: World,
        sim: SimConfig,
        num_particles: int = DEFAULT_PARTICLES,
        config: MKFConfig | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        self.config: MKFConfig = config or MKFConfig()
        super().__init__(world, sim, num_particles, self.config, device)
        self._noise = torch.empty(0)
        self.likelihood = RangeLikelihood(self.config.measurement_std)  # the EKF's range noise

    def covariances(self) -> torch.Tensor | None:
        """Each particle's covariance (B, K, 3, 3), or None before reset."""
        if self.batch_size == 0:
            return None
        p00, p01, p02, p11, p12, p22 = self._state[COV]
        rows = [torch.stack(r, -1) for r in ((p00, p01, p02), (p01, p11, p12), (p02, p12, p22))]
        return torch.stack(rows, -2)

    # --- steps ------------------------------------------------------------------------------

    def _build_grid(self) -> BeaconGrid:
        return BeaconGrid(self.tensors, self.sim.num_beacons)  # the EKF needs the beacons

    def _allocate(self, batch_size: int) -> None:
        self._noise = torch.empty(3, batch_size, self.num_particles, device=self.device)

    def _initialize(self, state: torch.Tensor, init_pose: torch.Tensor | None) -> None:
        c = self.config
        batch = state.shape[1]
        if init_pose is None:
            state[MEAN] = self._prior_pose(None, batch)
            var_xy, var_h = c.prior_std_xy**2, UNIFORM_HEADING_VAR
        else:
            state[MEAN] = init_pose.T[:, :, None]
            var_xy, var_h = c.init_std_xy**2, c.init_std_heading**2
        state[COV] = 0.0
        state[3] = var_xy
        state[6] = var_xy
        state[8] = var_h

    def _advance(
        self, motion: torch.Tensor, measurement: torch.Tensor, jitter: torch.Tensor | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.config
        state = self._state
        mean = state[MEAN]
        if jitter is not None:
            mean.addcmul_(self._noise.normal_(generator=self.generator), jitter)
        mean.add_(motion.T[:, :, None])
        state[3].add_(c.process_std_xy**2)
        state[6].add_(c.process_std_xy**2)
        state[8].add_(c.process_std_heading**2)
        if c.heading_from_motion:
            self._heading_update(motion)
        wrap_angle_(state[2])

        x, y = state[0], state[1]
        cell = self.grid.cell_index(x, y)
        rows, bx, by = self.grid.nearest(x, y, cell, with_beacons=True)
        assert bx is not None and by is not None
        loglik = self._range_update(torch.stack(rows), bx, by, measurement)
        wrap_angle_(state[2])
        return loglik, self.grid.cell_index(state[0], state[1])

    def _heading_update(self, motion: torch.Tensor) -> None:
        """Scalar Kalman update of the heading with the step direction (moving rows only)."""
        direction, moving = motion_heading(motion)
        p = self._state[COV]
        p02, p12, p22 = p[2], p[4], p[5]
        innovation = wrap_angle_(direction[:, None] - self._state[2])
        scale = moving[:, None] / (p22 + self.config.heading_std**2)  # 0 where it did not move
        g0, g1, g2 = p02 * scale, p12 * scale, p22 * scale  # the gain (times `moving`)
        self._state[0].addcmul_(g0, innovation)
        self._state[1].addcmul_(g1, innovation)
        self._state[2].addcmul_(g2, innovation)
        # P -= g (P e3)^T, elementwise for the six entries (a rank-one downdate).
        p[0].sub_(g0 * p02)
        p[1].sub_(g0 * p12)
        p[3].sub_(g1 * p12)
        p[2].sub_(g0 * p22)
        p[4].sub_(g1 * p22)
        p[5].sub_(g2 * p22)

    def _range_update(
        self, dist: torch.Tensor, bx: torch.Tensor, by: torch.Tensor, measurement: torch.Tensor
    ) -> torch.Tensor:
        """EKF update with the k ranges (see module docstring); returns log N(v; 0, S) without
        its constant -k/2 log(2 pi)."""
        r2 = self.likelihood.variance
        k = dist.shape[0]
        state = self._state
        x, y = state[0], state[1]
        dist = dist.clamp_min_(1e-6)
        ux = torch.sub(x, bx).div_(dist)  # H's first column (k, B, K)
        uy = torch.sub(y, by).div_(dist)
        v = torch.sub(measurement.T[:, :, None], dist)  # innovation (k, B, K)
        hxx, hxy, hyy = (ux * ux).sum(0), (ux * uy).sum(0), (uy * uy).sum(0)  # H^T H
        gx, gy = (ux * v).sum(0), (uy * v).sum(0)  # H^T v
        vv = (v * v).sum(0)

        prior = list(state[COV])
        info, det_prior = _sym3_inverse(prior)
        info[0] = info[0] + hxx / r2
        info[1] = info[1] + hxy / r2
        info[3] = info[3] + hyy / r2
        post, det_info = _sym3_inverse(info)
        p00, p01, p02, p11, p12, p22 = post
        dx = (p00 * gx + p01 * gy) / r2
        dy = (p01 * gx + p11 * gy) / r2
        dh = (p02 * gx + p12 * gy) / r2
        quad = (vv - gx * dx - gy * dy) / r2
        logdet = k * math.log(r2) + det_prior.log() + det_info.log()
        state[0].add_(dx)
        state[1].add_(dy)
        state[2].add_(dh)
        torch.stack(post, out=state[COV])
        return (quad + logdet).mul_(-0.5)


def _sym3_inverse(p: list[torch.Tensor]) -> tuple[list[torch.Tensor], torch.Tensor]:
    """Inverse and determinant of symmetric 3x3 matrices given as their entries
    (P00, P01, P02, P11, P12, P22), elementwise (adjugate over determinant)."""
    a, b, c, d, e, f = p
    c00 = d * f - e * e
    c01 = c * e - b * f
    c02 = b * e - c * d
    c11 = a * f - c * c
    c12 = b * c - a * e
    c22 = a * d - b * b
    det = (a * c00 + b * c01 + c * c02).clamp_min_(1e-30)
    return [t / det for t in (c00, c01, c02, c11, c12, c22)], det


@register_filter("mkf")
def build_mkf(
    world: World, sim: SimConfig, num_particles: int | None, device: torch.device
) -> MultiparticleKalmanFilter:
    return MultiparticleKalmanFilter(world, sim, num_particles or DEFAULT_PARTICLES, device=device)
