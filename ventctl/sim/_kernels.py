"""numba kernels of :mod:`ventctl.sim.compiled` (imported only by it, on the first compiled call).

Each is the numpy path's step written out per sample (see :mod:`ventctl.sim.compiled` for what they
implement and where their coefficients come from); ``cache=True``: compiled once, then loaded from disk;
``error_model="numpy"``: a division by zero gives inf/NaN as in numpy.
"""

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def tanh_flow(u, k, u_mid, scale, q_max):
    # TanhValve.flow: clip(scale (tanh(k (u - u_mid)) + 1), 0, q_max), NaN kept (as np.clip); evaluated
    # as scale (tanh(a) + 1) = 2 scale / (1 + exp(-2 a)), the same curve (to a few ulp) for one exp
    q = 2.0 * scale / (1.0 + np.exp(-2.0 * k * (u - u_mid)))
    if q < 0.0:
        return 0.0
    if q > q_max:
        return q_max
    return q


@numba.njit(cache=True, error_model="numpy")
def tanh_inverse(q, k, u_mid, scale, q_max, u_lo, u_hi):
    # TanhValve.inverse, the command clipped to [u_lo, u_hi] %
    q = min(max(q, 1e-12), q_max) if q == q else q
    a = q / scale - 1.0
    if a == a:
        a = min(max(a, -1.0 + 1e-15), 1.0 - 1e-15)
    u = u_mid + np.arctanh(a) / k
    if u < u_lo:
        return u_lo
    if u > u_hi:
        return u_hi
    return u


@numba.njit(cache=True, nogil=True, error_model="numpy")
def replay(starts, stops, u_in, q_flow, use_tanh, valve, u_out, p_meas, x0, A, B, C, D, p0, delay_n, delay_f,
           p_out, seg_err):
    # per phase (u_out 0 / 1) an LTI system: x+ = A x + B [qv, 1], p = p0 + C x + D [qv, 1]
    nx = A.shape[1]
    x = np.empty(nx)
    xn = np.empty(nx)
    k, u_mid, scale, q_max = valve[0], valve[1], valve[2], valve[3]
    err_insp = 0.0
    n_insp = 0
    u_last = np.nan
    q_last = np.nan
    delayed = delay_n > 0 or delay_f > 0.0
    for s in range(starts.shape[0]):
        a, b = starts[s], stops[s]
        for i in range(nx):
            x[i] = x0[s, i]
        e_seg = 0.0
        for t in range(a, b):
            uo = u_out[t]
            if uo == 0.0:
                ph = 0
            elif uo == 1.0:
                ph = 1
            else:
                return -1.0, -1     # not an on/off limb: the caller takes the general path
            if not use_tanh:
                qv = q_flow[t]
            elif u_in[t] != u_last:   # a repeated command (e.g. 0 over expiration) has the same flow
                u_last = u_in[t]
                qv = q_last = tanh_flow(u_last, k, u_mid, scale, q_max)
            else:
                qv = q_last
            p = p0 + D[ph, 0] * qv + D[ph, 1]
            if nx == 1:
                p += C[ph, 0] * x[0]
                x[0] = B[ph, 0, 0] * qv + B[ph, 0, 1] + A[ph, 0, 0] * x[0]
            else:
                for i in range(nx):
                    p += C[ph, i] * x[i]
                for i in range(nx):
                    acc = B[ph, i, 0] * qv + B[ph, i, 1]
                    for j in range(nx):
                        acc += A[ph, i, j] * x[j]
                    xn[i] = acc
                for i in range(nx):
                    x[i] = xn[i]
            p_out[t] = p
            if not delayed:              # scored in the same pass
                e = abs(p_meas[t] - p)
                e_seg += e
                if ph == 0:
                    err_insp += e
                    n_insp += 1
        if delayed:   # the delay line within the breath (first sample held), then the scores
            for t in range(b - 1, a - 1, -1):
                i0 = max(t - delay_n, a)
                if delay_f == 0.0:
                    p_out[t] = p_out[i0]
                else:
                    p_out[t] = (1.0 - delay_f) * p_out[i0] + delay_f * p_out[max(t - delay_n - 1, a)]
            for t in range(a, b):
                e = abs(p_meas[t] - p_out[t])
                e_seg += e
                if u_out[t] < 0.5:
                    err_insp += e
                    n_insp += 1
        seg_err[s] = e_seg
    return err_insp, n_insp


#: loops stepped together by :func:`pid_loop` (their states stay in L1; the loops of a block are
#: independent, so the processor overlaps them: one loop alone is a chain of dependent operations)
BLOCK = 64


@numba.njit(cache=True, nogil=True, error_model="numpy")
def pid_loop(target, u_out, kp, ki, kd, bias, b_w, alpha, dt, lo, hi, u_min, ff, ff_valve, valve, g_max, p_ref,
             peep, x_rest, Ad, Bd, C, D, p_open0, q_rest, delay_n, delay_f, limit,
             pressure, measured, flow, u_cmd, stable):
    nb, nt = target.shape
    nx = Ad.shape[0]
    k, u_mid, scale, q_max = valve[0], valve[1], valve[2], valve[3]
    fk, fu, fs, fq, f_lo, f_hi = ff_valve[0], ff_valve[1], ff_valve[2], ff_valve[3], ff_valve[4], ff_valve[5]
    q_closed = tanh_flow(0.0, k, u_mid, scale, q_max)   # the valve's flow at u = 0 (every expiratory step)
    delayed = delay_n > 0 or delay_f > 0.0
    a00, b0, c0 = Ad[0, 0], Bd[0], C[0]
    x = np.empty((nx, BLOCK))
    xn = np.empty((nx, BLOCK))
    po = np.empty(BLOCK)
    dq = np.empty(BLOCK)
    ok = np.empty(BLOCK, dtype=np.bool_)
    integral = np.empty(BLOCK)
    y_f = np.empty(BLOCK)
    fresh = np.empty(BLOCK, dtype=np.bool_)
    y = np.empty(BLOCK)
    ok_all = np.empty(BLOCK, dtype=np.bool_)
    for n0 in range(0, nb, BLOCK):
        m = min(BLOCK, nb - n0)
        for i in range(m):
            for j in range(nx):
                x[j, i] = x_rest[n0 + i, j]
            integral[i] = 0.0
            y_f[i] = 0.0
            fresh[i] = True
            ok_all[i] = True
            y[i] = peep[n0 + i]
        for t in range(nt):
            if nx > 1:
                for i in range(m):
                    po[i] = p_open0
                for j in range(nx):
                    for i in range(m):
                        po[i] += C[j] * x[j, i]
            for i in range(m):
                n = n0 + i
                # the controller (PID.step) on the previous sample's measurement
                yi = y[i]
                uo = u_out[n, t]
                if uo < 0.5:
                    r = target[n, t]
                    y_f_prev = yi if fresh[i] else y_f[i]
                    y_f_new = y_f_prev + alpha * (yi - y_f_prev)
                    d = -kd[n] * (y_f_new - y_f_prev) / dt
                    e = r - yi
                    u_raw = bias[n] + kp[n] * (b_w * r - yi) + integral[i] + d
                    u = u_raw
                    if u < lo:
                        u = lo
                    elif u > hi:
                        u = hi
                    if not ((u_raw >= hi and e > 0) or (u_raw <= lo and e < 0)):
                        integral[i] = integral[i] + ki[n] * dt * e
                    if ff:
                        u = tanh_inverse(u, fk, fu, fs, fq, f_lo, f_hi) if u > 0.0 else u_min
                    y_f[i] = y_f_new
                    fresh[i] = False
                    qv = tanh_flow(u, k, u_mid, scale, q_max) if u != 0.0 else q_closed
                else:
                    u = 0.0
                    integral[i] = 0.0
                    y_f[i] = yi
                    fresh[i] = True
                    qv = q_closed
                # the actuator (ValveAndLimb) and the exact plant step
                g = uo * g_max
                p_o = p_open0 + c0 * x[0, i] if nx == 1 else po[i]
                if g == 0.0:
                    Q = qv
                else:
                    Q = (qv - g * (p_o - p_ref[n])) / (1.0 + g * D)
                p = p_o + D * Q
                good = abs(p) <= limit
                if nx == 1:             # the one-state lung's step here, the others' below
                    x[0, i] = a00 * x[0, i] + b0 * (Q - q_rest) if good else x_rest[n, 0]
                else:
                    dq[i] = Q - q_rest
                    ok[i] = good
                if not good:             # diverged: NaN sample, the lung back to rest at its PEEP
                    ok_all[i] = False
                    p = np.nan
                pressure[n, t] = p
                flow[n, t] = Q
                u_cmd[n, t] = u
                y[i] = p
            if nx > 1:
                for j in range(nx):
                    for i in range(m):
                        acc = Bd[j] * dq[i]
                        for l in range(nx):
                            acc += Ad[j, l] * x[l, i]
                        xn[j, i] = acc
                for j in range(nx):
                    for i in range(m):
                        x[j, i] = xn[j, i] if ok[i] else x_rest[n0 + i, j]
            if delayed:
                i0 = max(t - delay_n, 0)
                i1 = max(t - delay_n - 1, 0)
                for i in range(m):
                    n = n0 + i
                    yd = pressure[n, i0] if delay_f == 0.0 else \
                        (1.0 - delay_f) * pressure[n, i0] + delay_f * pressure[n, i1]
                    measured[n, t] = yd
                    y[i] = yd
        for i in range(m):
            stable[n0 + i] = ok_all[i]
