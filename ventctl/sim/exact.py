"""Exact sampled-data simulation of a linear (affine) model with its input held over each sample (or
ramping to the next: a first-order hold, :func:`zoh` with ``ramp``).

:func:`zoh` is the zero-order-hold discretisation (``e^{A dt}`` and ``∫ e^{A s} ds B`` from one matrix
exponential of the block matrix ``[[A, B], [0, 0]] dt``, the same numbers as
``control.c2d(sys, dt, method="zoh")``, without importing python-control). :func:`lti_response` runs the
discrete system ``z⁺ = F z + G u``, ``y = H z + D u`` over a batch of rows at once: the output
powers ``H F^k`` by repeated doubling (a few matrix products instead of a loop over the samples) and the
forced part as a convolution of the Markov parameters with the input (FFT, numpy's). Both are exact up
to rounding; the fit's exact path (:mod:`ventctl.identify.nonlinear`) and the exact backend of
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


def output_powers(F: np.ndarray, H: np.ndarray, n: int) -> np.ndarray:
    """``H F^k`` for ``k = 0 .. n-1``, shape (n, ny, nz), by doubling: ``ceil(log2 n)`` products of the
    rows found so far (stacked as one matrix) with ``F^m`` (``m`` = 1, 2, 4, ...)."""
    H = np.atleast_2d(H)
    ny, nz = H.shape
    O = np.empty((n, ny, nz))
    O[0] = H
    m, Fm = 1, F
    while m < n:
        k = min(m, n - m)
        O[m:m + k] = (O[:k].reshape(k * ny, nz) @ Fm).reshape(k, ny, nz)
        m += k
        if m < n:
            Fm = Fm @ Fm                        # F^m
    return O


def matrix_powers(F: np.ndarray, n: int) -> np.ndarray:
    """``F^k`` for ``k = 0 .. n-1``, shape (n, nz, nz) (:func:`output_powers` with ``H = I``)."""
    return output_powers(F, np.eye(F.shape[0]), n)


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

    Notes
    -----
    The Markov parameters ``H F^k G`` convolve the inputs by FFT; an input column that is the same at
    every sample of a row (an affine term, a zero derivative) is summed instead (its response is the
    running sum of its Markov parameters), and the products are single matrix products over all the
    samples.
    """
    nb, nt, nu = u.shape
    ny, nz = np.atleast_2d(H).shape
    O = output_powers(F, H, nt)                        # (nt, ny, nz): H F^k
    ut = np.ascontiguousarray(u.transpose(1, 2, 0))    # (nt, nu, nb): time first, rows last
    y = (O.reshape(nt * ny, nz) @ z0.T).reshape(nt, ny, nb)
    y += (D @ ut.transpose(1, 0, 2).reshape(nu, nt * nb)).reshape(ny, nt, nb).transpose(1, 0, 2)
    if nt > 1:
        markov = (O[:-1].reshape((nt - 1) * ny, nz) @ G).reshape(nt - 1, ny, nu)   # H F^k G: k+1 samples later
        const = (ut == ut[:1]).all(axis=(0, 2))         # (nu,): the column is constant along every row
        c, v = np.flatnonzero(const), np.flatnonzero(~const)
        if c.size:
            # Σ_{j<k} H F^(k-1-j) G u = (Σ_{i<k} H F^i G) u for a constant u
            run = np.cumsum(markov[:, :, c], axis=0).reshape((nt - 1) * ny, c.size)
            y[1:] += (run @ ut[0, c]).reshape(nt - 1, ny, nb)
        if v.size:
            # time last (contiguous) for the FFTs
            n_fft = 1 << int(np.ceil(np.log2(2 * nt - 1)))
            mf = np.fft.rfft(np.ascontiguousarray(markov[:, :, v].transpose(1, 2, 0)), n=n_fft)   # (ny, nv, nf)
            uf = np.fft.rfft(np.ascontiguousarray(u[:, :, v].transpose(2, 0, 1)), n=n_fft)        # (nv, nb, nf)
            conv = np.fft.irfft(np.einsum("yvf,vbf->ybf", mf, uf), n=n_fft)[..., :nt - 1]         # (ny, nb, nt-1)
            y[1:] += conv.transpose(2, 0, 1)
    return y.transpose(2, 0, 1)
