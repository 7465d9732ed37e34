"""Exact sampled-data simulation of a linear (affine) model with its input held over each sample (or
ramping to the next: a first-order hold, :func:`zoh` with ``ramp``).

:func:`zoh` is the zero-order-hold discretisation (``e^{A dt}`` and ``∫ e^{A s} ds B`` from one matrix
exponential of the block matrix ``[[A, B], [0, 0]] dt``, the same numbers as
``control.c2d(sys, dt, method="zoh")``, without importing python-control). :func:`lti_response` runs the
discrete system ``z⁺ = F z + G u``, ``y = H z + D u`` over a batch of rows at once: the products
``H F^k`` by repeated doubling (a few batched matrix products instead of a loop over the samples) and
the forced part as a convolution of the Markov parameters with the input (FFT, numpy's). Both are exact
up to rounding; the fit's exact path (:mod:`ventctl.identify.nonlinear`) and the exact backend of
:class:`ventctl.sim.plant.SampledPlant` use them.
"""

from __future__ import annotations

import numpy as np

from ventctl.lazy import lazy_module

scipy_linalg = lazy_module("scipy.linalg")


def zoh(A: np.ndarray, B: np.ndarray, dt: float, ramp: tuple = ()) -> tuple[np.ndarray, np.ndarray]:
    """Zero-order-hold discretisation of ``dx/dt = A x + B u`` over ``dt`` (s).

    Returns ``(Ad, Bd)`` with ``x[k+1] = Ad x[k] + Bd u[k]`` exactly for ``u`` held over the period.
    ``ramp``: indices of input columns that also ramp within the period, ``u_j(t) = u_j[k] + s_j[k] (t -
    t_k)`` (a flow joined linearly to the next sample, a first-order hold); ``Bd`` then has one more
    column per ramp, ``∫₀^dt e^{A(dt - t)} B_j t dt``, the input matrix of the slopes ``s_j[k]``
    (Van Loan's block exponential ``expm([[A, B, 0], [0, 0, E], [0, 0, 0]] dt)``, ``E`` selecting the
    ramped columns).
    """
    A = np.atleast_2d(np.asarray(A, dtype=float))
    B = np.asarray(B, dtype=float).reshape(A.shape[0], -1)
    n, m = B.shape
    r = len(ramp)
    M = np.zeros((n + m + r, n + m + r))
    M[:n, :n], M[:n, n:n + m] = A, B
    for i, j in enumerate(ramp):
        M[n + j, n + m + i] = 1.0
    E = scipy_linalg.expm(M * float(dt))
    return E[:n, :n], E[:n, n:]


def output_powers(H: np.ndarray, F: np.ndarray, n: int) -> np.ndarray:
    """``H F^k`` for ``k = 0 .. n-1``, shape (n, ny, nz), by doubling (``ceil(log2 n)`` batched products
    of ``ny`` rows, and the squares ``F^(2^j)``)."""
    O = np.empty((n,) + H.shape)
    O[0] = H
    Fm, m = F, 1                                # Fm = F^m
    while m < n:
        k = min(m, n - m)
        O[m:m + k] = O[:k] @ Fm
        m += k
        if m < n:
            Fm = Fm @ Fm
    return O


def lti_response(F: np.ndarray, G: np.ndarray, H: np.ndarray, D: np.ndarray, z0: np.ndarray,
                 u: np.ndarray) -> np.ndarray:
    """Output of ``z[k+1] = F z[k] + G u[k]``, ``y[k] = H z[k] + D u[k]`` for a batch of rows.

    Parameters
    ----------
    F, G, H, D : ndarray
        (nz, nz), (nz, nu), (ny, nz), (ny, nu).
    z0 : ndarray (nb, nz)
        Initial state of every row.
    u : ndarray (nb, nt, nu)
        Inputs of each sample (what ``G`` maps: held values, or the slopes of ramped ones).

    Returns
    -------
    ndarray (nb, nt, ny)
        ``y[k] = H F^k z0 + Σ_{j<k} H F^(k-1-j) G u[j] + D u[k]``.
    """
    nb, nt, nu = u.shape
    O = output_powers(H, F, nt)                        # (nt, ny, nz): H F^k
    ut = np.ascontiguousarray(u.transpose(1, 2, 0))    # (nt, nu, nb): time first, rows last
    y = O @ z0.T + D @ ut                              # (nt, ny, nb)
    if nt > 1:
        markov = O[:-1] @ G                            # (nt-1, ny, nu): H F^k G, the response k+1 samples later
        n_fft = 1 << int(np.ceil(np.log2(2 * nt - 1)))
        conv = np.fft.irfft(np.fft.rfft(markov, n=n_fft, axis=0) @ np.fft.rfft(ut, n=n_fft, axis=0),
                            n=n_fft, axis=0)
        y[1:] += conv[:nt - 1]
    return y.transpose(2, 0, 1)
