"""Belief propagation for the EM baseline: the marginal of every keyframe once a candidate's
predicted factors join the current SLAM graph (step 3 of em.py), equal to gtsam.Marginals of
the combined graph without solving it again."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import gtsam
import numpy as np
from scipy import linalg, sparse
from scipy.sparse.linalg import splu

from vmnav.services.slam.backend import X, rebuild, to_factor
from vmnav.shared.messages import PoseGraph

if TYPE_CHECKING:
    from vmnav.services.planner.em import Prediction


class Propagator:
    """Marginals of every keyframe once predicted factors join the current graph, without
    solving the whole graph again (the low-rank covariance update of Ila et al., as Bruce's EM
    does it). Per graph, once: the marginals Sigma_i (gtsam.Marginals) and a sparse LU of the
    information matrix. Per candidate, with O the old keyframes the predicted factors touch and
    P the predicted keyframes, A the predicted factors' information over (O, P):

        dL  = A_OO - A_OP A_PP^-1 A_PO                 (P marginalised out of the new factors)
        S   = Sigma[:, O]                              (columns from the LU)
        Sigma'_i  = Sigma_i - S_i (I + dL S_OO)^-1 dL S_i^T        (every old keyframe)
        Sigma'_P  = A_PP^-1 + G Sigma'_OO G^T,  G = A_PP^-1 A_PO   (the predicted ones)

    which equals gtsam.Marginals of the combined graph (tests/test_em.py holds it to that)."""

    def __init__(self, message: PoseGraph) -> None:
        self.message = message
        self.graph, self.values = rebuild(message)
        self.keys = list(message.keys)
        self.index = {k: i for i, k in enumerate(self.keys)}
        marginals = gtsam.Marginals(self.graph, self.values)
        self.sigma = np.array([marginals.marginalCovariance(X(k)) for k in self.keys])
        self._lu: Any = None

    def _columns(self, rows: np.ndarray) -> np.ndarray:
        """Columns `rows` of the covariance (the inverse information matrix), (3K, len)."""
        if self._lu is None:
            # sparseJacobian_ numbers the variables by sorted key: X(k) sorts as k does
            order = np.argsort(np.asarray(self.keys))
            position = np.empty(len(order), dtype=np.int64)
            position[order] = np.arange(len(order))
            i, j, v = self.graph.linearize(self.values).sparseJacobian_()
            n = 3 * len(self.keys)
            j = j.astype(np.int64) - 1
            keep = j < n
            col = 3 * position[j[keep] // 3] + j[keep] % 3
            J = sparse.csc_matrix((v[keep], (i[keep].astype(np.int64) - 1, col)))
            self._lu = splu((J.T @ J).tocsc())
        e = np.zeros((3 * len(self.keys), len(rows)))
        e[rows, np.arange(len(rows))] = 1.0
        return self._lu.solve(e)

    def marginals(self, prediction: Prediction | None = None) -> np.ndarray:
        """Body-frame 3x3 marginals (K + P, 3, 3), the graph's keyframes then the predicted."""
        if prediction is None or not prediction.keys:
            return self.sigma
        predicted = set(prediction.keys)
        old = sorted({k for f in prediction.factors for k in f.keys if k not in predicted},
                     key=self.index.__getitem__)
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        ordering = gtsam.Ordering()
        for k in old:
            values.insert(X(k), self.values.atPose2(X(k)))
            ordering.push_back(X(k))
        for k, pose in zip(prediction.keys, prediction.poses, strict=True):
            values.insert(X(k), gtsam.Pose2(*pose))
            ordering.push_back(X(k))
        for f in prediction.factors:
            graph.add(to_factor(f))
        A = graph.linearize(values).hessian(ordering)[0]
        no = 3 * len(old)
        A_oo, A_op, A_pp = A[:no, :no], A[:no, no:], A[no:, no:]
        # A_PP is block tridiagonal (a chain; loops and heading factors add to its diagonal)
        band = 5
        n = len(A_pp)
        ab = np.zeros((band + 1, n))
        for d in range(band + 1):
            ab[band - d, d:] = np.diagonal(A_pp, d)
        both = linalg.solveh_banded(ab, np.hstack([A_op.T, np.eye(n)]), check_finite=False)
        G, A_pp_inv = both[:, :no], both[:, no:]  # A_PP^-1 A_PO, A_PP^-1
        dL = A_oo - A_op @ G
        rows = (3 * np.array([self.index[k] for k in old])[:, None] + np.arange(3)).reshape(-1)
        S = self._columns(rows)
        S_oo = S[rows]
        M = np.linalg.solve(np.eye(no) + dL @ S_oo, dL)
        blocks = S.reshape(len(self.keys), 3, no)
        past = self.sigma - np.einsum("kan,nm,kbm->kab", blocks, M, blocks)
        sigma_oo = S_oo - S_oo @ M @ S_oo
        P = len(prediction.keys)
        Gb = G.reshape(P, 3, no)
        future = (np.einsum("kakb->kab", A_pp_inv.reshape(P, 3, P, 3))
                  + np.einsum("kan,nm,kbm->kab", Gb, sigma_oo, Gb))
        return np.concatenate([past, future])
