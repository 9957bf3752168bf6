"""The sparse extended information filter (Thrun et al. 2004; Probabilistic Robotics, ch. 12).

The state is a planar pose and point landmarks, held as the information matrix Omega and vector
xi (Omega mu = xi), with the mean mu recovered approximately. Omega is kept sparse: the pose is
linked only to the *active* landmarks (at most ``max_active``), and each landmark to the few it was
active with. Every operation touches only the block B of the pose and the active landmarks, so its
cost depends on ``max_active``, not on the map's size:

- motion: Omega' = (G Omega^-1 G^T + R)^-1 by Woodbury on B (G moves only the pose), and
  xi' = xi + Omega'_BB mu'_B - Omega_BB mu_B;
- measurement: Omega += H^T Q^-1 H, xi += H^T Q^-1 (z - h(mu) + H mu), which activates the landmark;
- sparsification: the pose's links to the landmarks it deactivates are removed by the book's
  approximation (conditioning the deactivated landmarks' information away from the pose's), or, as the
  ESEIF does, the pose is marginalized out and relocalized from a few sightings held back from the update;
- mean recovery: B is solved exactly given the passive landmarks' means, and a few passive landmarks
  are relaxed each frame (Gauss-Seidel), round robin: the amortized recovery.

Written by hand: no library implements a SEIF. Omega is a dict of 2x2 and 3x2 blocks, because
its neighbourhoods are small and change every frame (a scipy sparse matrix would be rebuilt each time).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from backends import point_landmark

_ORIGIN_INFORMATION = 1e8  # the first pose's information: 0.1 mm, and far from Woodbury's cancellation at 1e12


class SparseInformationFilter:
    """Omega, xi and the recovered mean of a pose and N point landmarks."""

    def __init__(self, max_active: int, first_estimates: bool = True) -> None:
        self.max_active = max_active
        self.first_estimates = first_estimates  # Jacobians at first estimates, as the EKF (backends.ekf_slam)
        self.mu_x = np.zeros(3)  # the heading is kept unwrapped: wrapping it would break xi = Omega mu
        self.xi_x = np.zeros(3)
        self.omega_xx = np.eye(3) * _ORIGIN_INFORMATION  # the first pose is the origin
        self.pose_covariance = np.eye(3) / _ORIGIN_INFORMATION  # as of the last recovery
        self._pose_prior = np.zeros(3)  # the pose as last predicted, before the corrections
        self.mu = np.zeros((0, 2))
        self.first = np.zeros((0, 2))  # each landmark's mean when it was added
        self.xi = np.zeros((0, 2))
        self.omega = np.zeros((0, 2, 2))  # each landmark's own 2x2 block
        self.links: list[dict[int, np.ndarray]] = []  # landmark i -> {j: Omega_ij}
        self.pose_links: dict[int, np.ndarray] = {}  # active landmark j -> Omega_xj (3x2)
        self._relax_next = 0

    @property
    def n_landmarks(self) -> int:
        return len(self.mu)

    @property
    def active(self) -> list[int]:
        return list(self.pose_links)

    # -- the block of the pose and the active landmarks ------------------------------------------------

    def _gather(self, landmarks: list[int]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Omega, xi and mu on the pose and ``landmarks`` (dense, 3 + 2k). The blocks are written by one
        fancy assignment each kind, not one slice at a time: at 40 active that was 4 ms a frame."""
        k = len(landmarks)
        n = 3 + 2 * k
        omega = np.zeros((n, n))
        omega[:3, :3] = self.omega_xx
        xi, mu = np.empty(n), np.empty(n)
        xi[:3], mu[:3] = self.xi_x, self.mu_x
        if not k:
            return omega, xi, mu
        index = np.asarray(landmarks)
        xi[3:], mu[3:] = self.xi[index].ravel(), self.mu[index].ravel()
        view = omega[3:, 3:].reshape(k, 2, k, 2)  # view[a, :, b, :] is the block of landmarks a and b
        everyone = np.arange(k)
        view[everyone, :, everyone, :] = self.omega[index]
        linked = [(a, link) for a, j in enumerate(landmarks) if (link := self.pose_links.get(j)) is not None]
        if linked:
            rows = np.array([a for a, _ in linked])
            pose = omega[:3, 3:].reshape(3, k, 2)
            pose[:, rows, :] = np.stack([link for _, link in linked], axis=1)
            omega[3:, :3] = omega[:3, 3:].T
        pairs, blocks = [], []
        for a, j in enumerate(landmarks):
            links = self.links[j]
            for b in range(a + 1, k):
                block = links.get(landmarks[b])
                if block is not None:
                    pairs.append((a, b))
                    blocks.append(block)
        if pairs:
            a, b = np.array(pairs).T
            stacked = np.stack(blocks)
            view[a, :, b, :] = stacked
            view[b, :, a, :] = stacked.transpose(0, 2, 1)
        return omega, xi, mu

    def _scatter(self, landmarks: list[int], omega: np.ndarray, xi: np.ndarray, pose_linked: set[int]) -> None:
        """Write the block back; the pose stays linked to ``pose_linked`` only. Every pair of the block is
        linked: the motion update fills the block in, and so does sparsification."""
        self.omega_xx = 0.5 * (omega[:3, :3] + omega[:3, :3].T)
        self.xi_x = xi[:3].copy()
        k = len(landmarks)
        if not k:
            return
        index = np.asarray(landmarks)
        view = omega[3:, 3:].reshape(k, 2, k, 2)
        everyone = np.arange(k)
        own = view[everyone, :, everyone, :]
        self.omega[index] = 0.5 * (own + own.transpose(0, 2, 1))
        self.xi[index] = xi[3:].reshape(k, 2)
        # Each block kept is its own copy: a view into these stacks would keep a whole frame's stack alive.
        pose = omega[:3, 3:].reshape(3, k, 2).transpose(1, 0, 2)  # (k, 3, 2)
        a, b = np.triu_indices(k, 1)
        blocks = view[a, :, b, :]  # (pairs, 2, 2)
        pair = 0
        for r, j in enumerate(landmarks):
            if j in pose_linked:
                self.pose_links[j] = pose[r].copy()
            else:
                self.pose_links.pop(j, None)
            links = self.links[j]
            for i in landmarks[r + 1:]:
                block = blocks[pair].copy()
                links[i] = block
                self.links[i][j] = block.T
                pair += 1

    # -- the three updates --------------------------------------------------------------------------

    def predict(self, delta: np.ndarray, G: np.ndarray, R: np.ndarray) -> None:
        """Move the pose by ``delta`` (world frame, from a motion model with Jacobian G and noise R)."""
        landmarks = self.active
        omega, xi, mu = self._gather(landmarks)
        n = len(mu)
        moved = mu.copy()
        moved[:3] += delta
        if self.first_estimates:  # G at the previous prediction (FEJ-EKF), which keeps the heading unobservable
            G = G.copy()
            G[0, 2], G[1, 2] = -(moved[1] - self._pose_prior[1]), moved[0] - self._pose_prior[0]
        self._pose_prior = moved[:3].copy()
        G_inv = np.eye(n)
        G_inv[:3, :3] = np.linalg.inv(G)
        phi = G_inv.T @ omega @ G_inv
        # (R^-1 + Phi_xx)^-1 = R (I + Phi_xx R)^-1: R may be singular (a motion known exactly in some axis).
        middle = R @ np.linalg.inv(np.eye(3) + phi[:3, :3] @ R)
        omega_new = phi - phi[:, :3] @ middle @ phi[:3, :]
        xi_new = xi + omega_new @ moved - omega @ mu
        self._scatter(landmarks, omega_new, xi_new, set(landmarks))
        self.mu_x = moved[:3]

    def add_landmark(self, z: np.ndarray) -> int:
        """A new landmark where ``z`` puts it, with no information yet (the update that follows gives it)."""
        m, _, _ = point_landmark.inverse(self.mu_x, z)
        self.mu = np.vstack((self.mu, m))
        self.first = np.vstack((self.first, m))
        self.xi = np.vstack((self.xi, np.zeros(2)))
        self.omega = np.concatenate((self.omega, np.zeros((1, 2, 2))))
        self.links.append({})
        return self.n_landmarks - 1

    def predicted(self, j: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """h(mu_x, mu_j), and H_x and H_m at the first estimates (or at the mean)."""
        h, H_x, H_m = point_landmark.predict(self.mu_x, self.mu[j])
        if self.first_estimates:
            _, H_x, H_m = point_landmark.predict(self._pose_prior, self.first[j])
        return h, H_x, H_m

    def update(self, j: int, z: np.ndarray, R: np.ndarray) -> np.ndarray:
        """Fold in the observation of landmark ``j``; returns the innovation (at the recovered mean)."""
        h, H_x, H_m = self.predicted(j)
        W = np.linalg.inv(R)
        target = z - h + H_x @ self.mu_x + H_m @ self.mu[j]
        self.omega_xx = self.omega_xx + H_x.T @ W @ H_x
        self.pose_links[j] = self.pose_links.get(j, np.zeros((3, 2))) + H_x.T @ W @ H_m
        self.omega[j] = self.omega[j] + H_m.T @ W @ H_m
        self.xi_x = self.xi_x + H_x.T @ W @ target
        self.xi[j] = self.xi[j] + H_m.T @ W @ target
        return z - h

    def sparsify(self) -> int:
        """Deactivate the landmarks most weakly linked to the pose beyond ``max_active``; returns how many."""
        landmarks = self.active
        excess = len(landmarks) - self.max_active
        if excess <= 0:
            return 0
        # The weakest links go: on Victoria Park (30 active) that left the map 2.1 m RMS from the optimum
        # against 6.6 m when the least recently seen go, and 0.21 m from the EKF after 1500 frames against 0.83.
        landmarks.sort(key=lambda j: float(np.linalg.norm(self.pose_links[j])))
        leaving, staying = landmarks[:excess], landmarks[excess:]
        order = staying + leaving
        omega, xi, mu = self._gather(order)
        n, kept = len(mu), 3 + 2 * len(staying)
        x, m0 = np.arange(3), np.arange(kept, n)
        omega_1 = _marginalized(omega, m0)
        omega_2 = _marginalized(omega, np.concatenate((x, m0)))
        omega_3 = _marginalized(omega, x)
        approx = omega_1 - omega_2 + omega_3
        self._scatter(order, approx, xi + (approx - omega) @ mu, set(staying))
        return excess

    def relocalize(self, held: list[tuple[int, np.ndarray, np.ndarray]]) -> int:
        """ESEIF's sparsification (Walter, Eustice and Leonard 2007): the pose marginalized out exactly, then found
        again from the ``held`` sightings (landmark, z, R) alone, so it is linked to their landmarks only. Nothing is
        approximated: the information the old pose shared with the new is dropped, which is conservative. Returns
        how many landmarks were deactivated."""
        landmarks = self.active
        omega, xi, _ = self._gather(landmarks)
        gain = np.linalg.solve(omega[:3, :3], omega[:3, 3:])
        marginal = np.zeros_like(omega)
        marginal[3:, 3:] = omega[3:, 3:] - omega[3:, :3] @ gain
        reduced = np.zeros_like(xi)
        reduced[3:] = xi[3:] - gain.T @ xi[:3]
        self._scatter(landmarks, marginal, reduced, set())
        for j, z, R in held:
            self.update(j, z, R)
        return len(set(landmarks) - {j for j, _, _ in held})

    # -- the mean ----------------------------------------------------------------------------------

    def recover(self, relax: int) -> None:
        """The pose and active landmarks solved given the passive ones; then ``relax`` passive ones relaxed."""
        landmarks = self.active
        omega, xi, _ = self._gather(landmarks)
        rhs = xi.copy()
        inside = set(landmarks)
        rows, blocks, passive = [], [], []  # each active landmark's links to passive ones, applied at once
        for a, j in enumerate(landmarks):
            for i, block in self.links[j].items():
                if i not in inside:
                    rows.append(a)
                    blocks.append(block)
                    passive.append(i)
        if rows:
            np.subtract.at(rhs[3:].reshape(-1, 2), rows, np.einsum("pij,pj->pi", np.stack(blocks), self.mu[passive]))
        covariance = np.linalg.inv(omega)
        solved = covariance @ rhs
        self.pose_covariance = covariance[:3, :3]  # given the passive landmarks: a lower bound
        self.mu_x = solved[:3]
        for a, j in enumerate(landmarks):
            self.mu[j] = solved[3 + 2 * a:5 + 2 * a]
        for _ in range(min(relax, self.n_landmarks)):
            i = self._relax_next % self.n_landmarks
            self._relax_next += 1
            if i not in inside:
                self.relax(i)

    def relax(self, i: int) -> None:
        """Landmark ``i``'s mean given its neighbours' (one Gauss-Seidel step); i must be passive."""
        rhs = self.xi[i] - sum((block @ self.mu[j] for j, block in self.links[i].items()), np.zeros(2))
        self.mu[i] = np.linalg.solve(self.omega[i], rhs)

    def local_covariance(self, j: int) -> np.ndarray:
        """The joint covariance of the pose and landmark ``j`` over their Markov blanket (the active
        landmarks and j's neighbours), for data association: 5x5."""
        blanket = [i for i in dict.fromkeys([*self.active, *self.links[j]]) if i != j]
        omega, _, _ = self._gather([j, *blanket])
        return np.linalg.inv(omega)[:5, :5]

    def sparse_information(self) -> scipy.sparse.csc_matrix:
        """The whole Omega as a sparse matrix (pose first, then the landmarks' x, y). Each kind of block is placed
        by one stacked index computation: one block at a time, 50,000 landmarks' took minutes."""
        N = self.n_landmarks
        starts = 3 + 2 * np.arange(N)
        parts = [_placed(np.zeros(1, np.int64), np.zeros(1, np.int64), self.omega_xx[None]), _placed(starts, starts, self.omega)]
        counts = np.fromiter((len(links) for links in self.links), np.int64, N)
        if counts.sum():
            others = np.fromiter((i for links in self.links for i in links), np.int64, counts.sum())
            stack = np.stack([block for links in self.links for block in links.values()])
            parts.append(_placed(np.repeat(starts, counts), 3 + 2 * others, stack))
        if self.pose_links:
            linked = np.fromiter(self.pose_links, np.int64, len(self.pose_links))
            stack = np.stack(list(self.pose_links.values()))
            parts.append(_placed(np.zeros(len(linked), np.int64), 3 + 2 * linked, stack))
            parts.append(_placed(3 + 2 * linked, np.zeros(len(linked), np.int64), stack.transpose(0, 2, 1)))
        rows, cols, values = (np.concatenate(part) for part in zip(*parts))
        n = 3 + 2 * N
        return scipy.sparse.csc_matrix((values, (rows, cols)), (n, n))

    def solve_mean(self) -> None:
        """The exact mean of the information form (one sparse solve)."""
        xi = np.concatenate((self.xi_x, self.xi.ravel()))
        solved = scipy.sparse.linalg.spsolve(self.sparse_information(), xi)
        self.mu_x, self.mu = solved[:3], solved[3:].reshape(-1, 2)


def _placed(rows0: np.ndarray, cols0: np.ndarray, stack: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Row and column indices and values of the blocks ``stack`` (B, h, w) whose top-left corners are (rows0, cols0)."""
    h, w = stack.shape[1:]
    rows = np.broadcast_to(rows0[:, None, None] + np.arange(h)[None, :, None], stack.shape)
    cols = np.broadcast_to(cols0[:, None, None] + np.arange(w)[None, None, :], stack.shape)
    return rows.ravel(), cols.ravel(), stack.ravel()


def _marginalized(omega: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Omega with the variables ``out`` marginalized (Schur complement), zeros in their rows and columns."""
    keep = np.setdiff1d(np.arange(len(omega)), out)
    result = np.zeros_like(omega)
    schur = omega[np.ix_(keep, keep)] - omega[np.ix_(keep, out)] @ np.linalg.solve(omega[np.ix_(out, out)],
                                                                                    omega[np.ix_(out, keep)])
    result[np.ix_(keep, keep)] = schur
    return result
