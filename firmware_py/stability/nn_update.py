"""The NN weight update dw(t) = eta dPhi/dw^T v + alpha dw(t-1) (thesis 4.23-4.27).

What can be said, with its status:

* *analytic, frozen regressor, linear output layer*: the output-layer weights W enter the
  network output linearly, Phi = W phi with phi = [hidden outputs, 1]. If the training signal is
  a static map of the output error, v = G (target - W phi) with G symmetric positive definite
  (for the feedback-error / RCT schemes, G ~ D^{-1} when the loop is fast; an approximation),
  and phi is frozen, each error mode obeys the heavy-ball recursion
      e_{n+1} = (1 + alpha - eta mu p) e_n - alpha e_{n-1},  p = ||phi||^2, mu in eig(G),
  stable iff |alpha| < 1 and 0 < eta mu p < 2 (1 + alpha). Sigmoid hidden outputs lie in (0, 1)
  and the bias input is 1, so p < n_H + 1 and
      eta < 2 (1 + alpha) / ((n_H + 1) mu_max)
  is sufficient for this frozen model (n_H = 6, alpha = 0.9: eta < 0.543 / mu_max).
* Not claimed: stability of the whole closed loop with the hidden layer adapting and the
  plant between the network output and v. That is only *empirical* (the reproductions).
"""
from __future__ import annotations

import numpy as np

from firmware_py.errors import ConfigError, check_positive


def heavy_ball_eta_max(p, alpha, mu_max=1.0) -> float:
    """sup eta for which the frozen heavy-ball recursion is stable: 2 (1 + alpha)/(p mu_max)."""
    p, mu_max = check_positive("p", p), check_positive("mu_max", mu_max)
    if not (-1.0 < alpha < 1.0):
        raise ConfigError("alpha", alpha, "a number in (-1, 1)")
    return 2.0 * (1.0 + alpha) / (p * mu_max)


def output_layer_eta_max(n_hidden, alpha, mu_max=1.0) -> float:
    """Sufficient bound for any frozen sigmoid-layer output (p < n_hidden + 1)."""
    if int(n_hidden) != n_hidden or n_hidden < 1:
        raise ConfigError("n_hidden", n_hidden, "an integer >= 1")
    return heavy_ball_eta_max(n_hidden + 1.0, alpha, mu_max)


def heavy_ball_matrix(eta, alpha, p, mu) -> np.ndarray:
    return np.array([[1.0 + alpha - eta * mu * p, -alpha], [1.0, 0.0]])


def heavy_ball_rho(eta, alpha, p, mu) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(heavy_ball_matrix(eta, alpha, p, mu)))))


def simulate_output_layer(eta, alpha, phi, G, target, n_steps, W0=None, blowup=1e12,
                          settle=0.0):
    """Run the actual update W += eta v phi^T + alpha dW_prev with v = G (target - W phi).
    Returns the error norms; once they exceed ``blowup`` times the first the rest are inf, and
    once they fall below ``settle`` times the first the rest repeat that value."""
    phi = np.asarray(phi, float)
    G = np.atleast_2d(np.asarray(G, float))
    target = np.atleast_1d(np.asarray(target, float))
    W = np.zeros((len(target), len(phi))) if W0 is None else np.array(W0, float)
    dW = np.zeros_like(W)
    errs = np.empty(n_steps + 1)
    for n in range(n_steps + 1):
        e = target - W @ phi
        errs[n] = np.linalg.norm(e)
        if errs[n] > blowup * errs[0]:
            errs[n:] = np.inf
            break
        if n > 0 and errs[n] < settle * errs[0]:
            errs[n:] = errs[n]
            break
        if n == n_steps:
            break
        dW = eta * np.outer(G @ e, phi) + alpha * dW
        W = W + dW
    return errs
