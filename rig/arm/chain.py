"""A serial chain of revolute and prismatic joints (an arm read from a URDF), as numba kernels:
forward kinematics, the geometric Jacobian of the task frame, inverse dynamics (RNEA), the
joint-space inertia matrix (CRBA) and forward dynamics by CRBA and a Cholesky solve.

Featherstone's algorithms in body coordinates. A spatial motion vector is (angular, linear
velocity of the body's origin), a spatial force (moment about the origin, force); a body's
inertia is kept as mass m, first moment h = m c and the rotational inertia I_O about its
origin (rig.arm.plant's layout), so that I v = (I_O w + h x v, m v - h x w).

Every sum runs in a fixed order, with no fastmath: the emulator and the offline simulator
call these same functions and must agree to the bit. They index arrays in full (arr[i, r, c])
and write into the workspace's groups (rig.arm.kinematics.Frames, Dynamics): in numba an
array view or a temporary array costs more than the arithmetic of a joint.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from rig.arm.kinematics import PRISMATIC, Dynamics, Frames, Kinematics
from rig.arm.planar2 import sign
from rig.arm.plant import (
    ARMATURE,
    BODY_FIELDS,
    C_DIST_SIGN,
    C_DIST_TASK,
    C_DIST_W,
    C_FEPS,
    CHAIN_HEADER,
    COULOMB,
    DIST_AMP,
    GRAVITY_X,
    GRAVITY_Y,
    GRAVITY_Z,
    HX,
    HY,
    HZ,
    IXX,
    IXY,
    IXZ,
    IYY,
    IYZ,
    IZZ,
    JOINT_FIELDS,
    MASS,
    VISCOUS,
)


@njit(cache=True, inline="always")
def _rotation(x: float, y: float, z: float, angle: float, out: np.ndarray) -> None:
    """out = the rotation by angle about the unit axis (x, y, z) (Rodrigues)."""
    c, s = math.cos(angle), math.sin(angle)
    t = 1.0 - c
    out[0, 0] = t * x * x + c
    out[0, 1] = t * x * y - s * z
    out[0, 2] = t * x * z + s * y
    out[1, 0] = t * x * y + s * z
    out[1, 1] = t * y * y + c
    out[1, 2] = t * y * z - s * x
    out[2, 0] = t * x * z - s * y
    out[2, 1] = t * y * z + s * x
    out[2, 2] = t * z * z + c


@njit(cache=True, inline="always")
def body_poses(kin: Kinematics, q: np.ndarray, fr: Frames) -> None:
    """Each body's pose in the previous body's frame (R_rel, p_rel) and in the base's (R, p)."""
    n = kin.joint_type.shape[0]
    A, a, Rr, pr, R, p, J = kin.joint_R, kin.joint_axis, fr.R_rel, fr.p_rel, fr.R, fr.p, fr.r33
    for i in range(n):
        if kin.joint_type[i] == PRISMATIC:
            for r in range(3):
                along = A[i, r, 0] * a[i, 0] + A[i, r, 1] * a[i, 1] + A[i, r, 2] * a[i, 2]
                pr[i, r] = kin.joint_p[i, r] + along * q[i]
                for c in range(3):
                    Rr[i, r, c] = A[i, r, c]
        else:
            _rotation(a[i, 0], a[i, 1], a[i, 2], q[i], J)
            for r in range(3):
                pr[i, r] = kin.joint_p[i, r]
                for c in range(3):
                    Rr[i, r, c] = A[i, r, 0] * J[0, c] + A[i, r, 1] * J[1, c] + A[i, r, 2] * J[2, c]
        if i == 0:
            for r in range(3):
                p[0, r] = pr[0, r]
                for c in range(3):
                    R[0, r, c] = Rr[0, r, c]
        else:
            for r in range(3):
                p[i, r] = (
                    p[i - 1, r]
                    + R[i - 1, r, 0] * pr[i, 0]
                    + R[i - 1, r, 1] * pr[i, 1]
                    + R[i - 1, r, 2] * pr[i, 2]
                )
                for c in range(3):
                    R[i, r, c] = (
                        R[i - 1, r, 0] * Rr[i, 0, c]
                        + R[i - 1, r, 1] * Rr[i, 1, c]
                        + R[i - 1, r, 2] * Rr[i, 2, c]
                    )


@njit(cache=True, inline="always")
def task_frame(kin: Kinematics, fr: Frames) -> None:
    """The task frame's pose in the base frame (fr.task_R, fr.task_p), from body_poses."""
    b = kin.task_body
    tR, tp, R, p = kin.task_R, kin.task_p, fr.R, fr.p
    for r in range(3):
        if b < 0:
            fr.task_p[r] = tp[r]
            for c in range(3):
                fr.task_R[r, c] = tR[r, c]
            continue
        fr.task_p[r] = p[b, r] + R[b, r, 0] * tp[0] + R[b, r, 1] * tp[1] + R[b, r, 2] * tp[2]
        for c in range(3):
            fr.task_R[r, c] = R[b, r, 0] * tR[0, c] + R[b, r, 1] * tR[1, c] + R[b, r, 2] * tR[2, c]


@njit(cache=True, inline="always")
def jacobian6(kin: Kinematics, fr: Frames) -> None:
    """fr.J6: the task frame's geometric Jacobian in the base frame, rows (v, w), from
    body_poses and task_frame. Joints beyond the task frame's body do not move it."""
    n = kin.joint_type.shape[0]
    R, a, J6 = fr.R, kin.joint_axis, fr.J6
    for j in range(n):
        if j > kin.task_body:
            for r in range(6):
                J6[r, j] = 0.0
            continue
        z0 = R[j, 0, 0] * a[j, 0] + R[j, 0, 1] * a[j, 1] + R[j, 0, 2] * a[j, 2]
        z1 = R[j, 1, 0] * a[j, 0] + R[j, 1, 1] * a[j, 1] + R[j, 1, 2] * a[j, 2]
        z2 = R[j, 2, 0] * a[j, 0] + R[j, 2, 1] * a[j, 1] + R[j, 2, 2] * a[j, 2]
        if kin.joint_type[j] == PRISMATIC:
            J6[0, j], J6[1, j], J6[2, j] = z0, z1, z2
            J6[3, j] = J6[4, j] = J6[5, j] = 0.0
        else:
            d0 = fr.task_p[0] - fr.p[j, 0]
            d1 = fr.task_p[1] - fr.p[j, 1]
            d2 = fr.task_p[2] - fr.p[j, 2]
            J6[0, j] = z1 * d2 - z2 * d1
            J6[1, j] = z2 * d0 - z0 * d2
            J6[2, j] = z0 * d1 - z1 * d0
            J6[3, j], J6[4, j], J6[5, j] = z0, z1, z2


@njit(cache=True, inline="always")
def _body(n: int, b: int) -> int:
    """Where body b's inertia starts in a chain's plant vector."""
    return CHAIN_HEADER + JOINT_FIELDS * n + BODY_FIELDS * b


@njit(cache=True, inline="always")
def _joint(j: int) -> int:
    return CHAIN_HEADER + JOINT_FIELDS * j


@njit(cache=True, inline="always")
def _apply_inertia(I: np.ndarray, at: int, v: np.ndarray, vi: int, out: np.ndarray, oi: int) -> None:
    """out[oi, :] = I v[vi, :] for the spatial inertia (m, h, I_O) at I[at:] and the motion
    v[vi] = (w, u): (I_O w + h x u, m u - h x w). 2-D rows, no views."""
    m, hx, hy, hz = I[at + MASS], I[at + HX], I[at + HY], I[at + HZ]
    w0, w1, w2, u0, u1, u2 = v[vi, 0], v[vi, 1], v[vi, 2], v[vi, 3], v[vi, 4], v[vi, 5]
    out[oi, 0] = I[at + IXX] * w0 + I[at + IXY] * w1 + I[at + IXZ] * w2 + (hy * u2 - hz * u1)
    out[oi, 1] = I[at + IXY] * w0 + I[at + IYY] * w1 + I[at + IYZ] * w2 + (hz * u0 - hx * u2)
    out[oi, 2] = I[at + IXZ] * w0 + I[at + IYZ] * w1 + I[at + IZZ] * w2 + (hx * u1 - hy * u0)
    out[oi, 3] = m * u0 - (hy * w2 - hz * w1)
    out[oi, 4] = m * u1 - (hz * w0 - hx * w2)
    out[oi, 5] = m * u2 - (hx * w1 - hy * w0)


@njit(cache=True, inline="always")
def _apply_composite(Ic: np.ndarray, i: int, v: np.ndarray, out: np.ndarray) -> None:
    """out[0, :] = Ic[i] v[0, :]: _apply_inertia for a composite inertia's row."""
    m, hx, hy, hz = Ic[i, MASS], Ic[i, HX], Ic[i, HY], Ic[i, HZ]
    w0, w1, w2, u0, u1, u2 = v[0, 0], v[0, 1], v[0, 2], v[0, 3], v[0, 4], v[0, 5]
    out[0, 0] = Ic[i, IXX] * w0 + Ic[i, IXY] * w1 + Ic[i, IXZ] * w2 + (hy * u2 - hz * u1)
    out[0, 1] = Ic[i, IXY] * w0 + Ic[i, IYY] * w1 + Ic[i, IYZ] * w2 + (hz * u0 - hx * u2)
    out[0, 2] = Ic[i, IXZ] * w0 + Ic[i, IYZ] * w1 + Ic[i, IZZ] * w2 + (hx * u1 - hy * u0)
    out[0, 3] = m * u0 - (hy * w2 - hz * w1)
    out[0, 4] = m * u1 - (hz * w0 - hx * w2)
    out[0, 5] = m * u2 - (hx * w1 - hy * w0)


@njit(cache=True, inline="always")
def rnea(
    kin: Kinematics,
    plant: np.ndarray,
    qd: np.ndarray,
    qdd: np.ndarray,
    fr: Frames,
    dyn: Dynamics,
    tau: np.ndarray,
) -> None:
    """Inverse dynamics with gravity, tau = M(q) q'' + C(q, q') q' + G(q), the rotor inertias
    in M (no friction), from the body poses of body_poses(q)."""
    n = kin.joint_type.shape[0]
    E, r, v, a, f, s = fr.R_rel, fr.p_rel, dyn.vel, dyn.acc, dyn.force, kin.joint_axis
    scratch = dyn.inertia  # body i's I v (its first six columns); CRBA fills it afresh after
    for i in range(n):
        if i == 0:
            pw0 = pw1 = pw2 = pu0 = pu1 = pu2 = 0.0
            # the base accelerates upwards: gravity as a fictitious acceleration
            pa0 = pa1 = pa2 = 0.0
            pb0, pb1, pb2 = -plant[GRAVITY_X], -plant[GRAVITY_Y], -plant[GRAVITY_Z]
        else:
            pw0, pw1, pw2, pu0, pu1, pu2 = (
                v[i - 1, 0],
                v[i - 1, 1],
                v[i - 1, 2],
                v[i - 1, 3],
                v[i - 1, 4],
                v[i - 1, 5],
            )
            pa0, pa1, pa2, pb0, pb1, pb2 = (
                a[i - 1, 0],
                a[i - 1, 1],
                a[i - 1, 2],
                a[i - 1, 3],
                a[i - 1, 4],
                a[i - 1, 5],
            )
        r0, r1, r2 = r[i, 0], r[i, 1], r[i, 2]
        # motion transform to the child: w' = E^T w, u' = E^T (u + w x r)
        lu0 = pu0 + (pw1 * r2 - pw2 * r1)
        lu1 = pu1 + (pw2 * r0 - pw0 * r2)
        lu2 = pu2 + (pw0 * r1 - pw1 * r0)
        la0 = pb0 + (pa1 * r2 - pa2 * r1)
        la1 = pb1 + (pa2 * r0 - pa0 * r2)
        la2 = pb2 + (pa0 * r1 - pa1 * r0)
        for k in range(3):
            v[i, k] = E[i, 0, k] * pw0 + E[i, 1, k] * pw1 + E[i, 2, k] * pw2
            v[i, 3 + k] = E[i, 0, k] * lu0 + E[i, 1, k] * lu1 + E[i, 2, k] * lu2
            a[i, k] = E[i, 0, k] * pa0 + E[i, 1, k] * pa1 + E[i, 2, k] * pa2
            a[i, 3 + k] = E[i, 0, k] * la0 + E[i, 1, k] * la1 + E[i, 2, k] * la2
        rot = kin.joint_type[i] != PRISMATIC
        off = 0 if rot else 3
        # v x (S q'): the velocity-product acceleration (before adding S q' to v)
        sq0, sq1, sq2 = s[i, 0] * qd[i], s[i, 1] * qd[i], s[i, 2] * qd[i]
        w0, w1, w2, u0, u1, u2 = v[i, 0], v[i, 1], v[i, 2], v[i, 3], v[i, 4], v[i, 5]
        if rot:
            a[i, 0] += w1 * sq2 - w2 * sq1
            a[i, 1] += w2 * sq0 - w0 * sq2
            a[i, 2] += w0 * sq1 - w1 * sq0
            a[i, 3] += u1 * sq2 - u2 * sq1
            a[i, 4] += u2 * sq0 - u0 * sq2
            a[i, 5] += u0 * sq1 - u1 * sq0
        else:
            a[i, 3] += w1 * sq2 - w2 * sq1
            a[i, 4] += w2 * sq0 - w0 * sq2
            a[i, 5] += w0 * sq1 - w1 * sq0
        for k in range(3):
            v[i, off + k] += s[i, k] * qd[i]
            a[i, off + k] += s[i, k] * qdd[i]
        # f = I a + v x* (I v)
        b = _body(n, i)
        _apply_inertia(plant, b, a, i, f, i)
        _apply_inertia(plant, b, v, i, scratch, i)
        w0, w1, w2, u0, u1, u2 = v[i, 0], v[i, 1], v[i, 2], v[i, 3], v[i, 4], v[i, 5]
        n0, n1, n2, g0, g1, g2 = (
            scratch[i, 0],
            scratch[i, 1],
            scratch[i, 2],
            scratch[i, 3],
            scratch[i, 4],
            scratch[i, 5],
        )
        f[i, 0] += (w1 * n2 - w2 * n1) + (u1 * g2 - u2 * g1)
        f[i, 1] += (w2 * n0 - w0 * n2) + (u2 * g0 - u0 * g2)
        f[i, 2] += (w0 * n1 - w1 * n0) + (u0 * g1 - u1 * g0)
        f[i, 3] += w1 * g2 - w2 * g1
        f[i, 4] += w2 * g0 - w0 * g2
        f[i, 5] += w0 * g1 - w1 * g0
    for i in range(n - 1, -1, -1):
        off = 0 if kin.joint_type[i] != PRISMATIC else 3
        tau[i] = (
            s[i, 0] * f[i, off]
            + s[i, 1] * f[i, off + 1]
            + s[i, 2] * f[i, off + 2]
            + plant[_joint(i) + ARMATURE] * qdd[i]
        )
        if i > 0:
            # to the parent: n' = E n + r x (E f), f' = E f
            r0, r1, r2 = r[i, 0], r[i, 1], r[i, 2]
            ef0 = E[i, 0, 0] * f[i, 3] + E[i, 0, 1] * f[i, 4] + E[i, 0, 2] * f[i, 5]
            ef1 = E[i, 1, 0] * f[i, 3] + E[i, 1, 1] * f[i, 4] + E[i, 1, 2] * f[i, 5]
            ef2 = E[i, 2, 0] * f[i, 3] + E[i, 2, 1] * f[i, 4] + E[i, 2, 2] * f[i, 5]
            f[i - 1, 0] += (
                E[i, 0, 0] * f[i, 0] + E[i, 0, 1] * f[i, 1] + E[i, 0, 2] * f[i, 2] + (r1 * ef2 - r2 * ef1)
            )
            f[i - 1, 1] += (
                E[i, 1, 0] * f[i, 0] + E[i, 1, 1] * f[i, 1] + E[i, 1, 2] * f[i, 2] + (r2 * ef0 - r0 * ef2)
            )
            f[i - 1, 2] += (
                E[i, 2, 0] * f[i, 0] + E[i, 2, 1] * f[i, 1] + E[i, 2, 2] * f[i, 2] + (r0 * ef1 - r1 * ef0)
            )
            f[i - 1, 3] += ef0
            f[i - 1, 4] += ef1
            f[i - 1, 5] += ef2


@njit(cache=True, inline="always")
def crba(kin: Kinematics, plant: np.ndarray, fr: Frames, dyn: Dynamics) -> None:
    """dyn.M: the joint-space inertia matrix at the body poses of body_poses(q), with each
    joint's rotor inertia (armature) on the diagonal."""
    n = kin.joint_type.shape[0]
    Ic, E, r, s, M = dyn.inertia, fr.R_rel, fr.p_rel, kin.joint_axis, dyn.M
    A, B = dyn.a33, dyn.b33
    F = dyn.vel  # row 0 as scratch: CRBA runs after RNEA, whose velocities it no longer needs
    S = dyn.acc
    for i in range(n):
        b = _body(n, i)
        for k in range(BODY_FIELDS):
            Ic[i, k] = plant[b + k]
    # composite inertias, tip to base: Ic[i-1] += Ic[i] seen from body i-1
    for i in range(n - 1, 0, -1):
        m = Ic[i, MASS]
        hx, hy, hz = Ic[i, HX], Ic[i, HY], Ic[i, HZ]
        h0 = E[i, 0, 0] * hx + E[i, 0, 1] * hy + E[i, 0, 2] * hz
        h1 = E[i, 1, 0] * hx + E[i, 1, 1] * hy + E[i, 1, 2] * hz
        h2 = E[i, 2, 0] * hx + E[i, 2, 1] * hy + E[i, 2, 2] * hz
        # R I_O R^T
        I00, I01, I02 = Ic[i, IXX], Ic[i, IXY], Ic[i, IXZ]
        I11, I12, I22 = Ic[i, IYY], Ic[i, IYZ], Ic[i, IZZ]
        for row in range(3):
            A[row, 0] = E[i, row, 0] * I00 + E[i, row, 1] * I01 + E[i, row, 2] * I02
            A[row, 1] = E[i, row, 0] * I01 + E[i, row, 1] * I11 + E[i, row, 2] * I12
            A[row, 2] = E[i, row, 0] * I02 + E[i, row, 1] * I12 + E[i, row, 2] * I22
        for row in range(3):
            for col in range(3):
                B[row, col] = A[row, 0] * E[i, col, 0] + A[row, 1] * E[i, col, 1] + A[row, 2] * E[i, col, 2]
        # the parallel-axis shift to the parent's origin, for h rotated (h0..2) at offset r
        r0, r1, r2 = r[i, 0], r[i, 1], r[i, 2]
        diag = 2.0 * (h0 * r0 + h1 * r1 + h2 * r2) + m * (r0 * r0 + r1 * r1 + r2 * r2)
        Ic[i - 1, MASS] += m
        Ic[i - 1, HX] += h0 + m * r0
        Ic[i - 1, HY] += h1 + m * r1
        Ic[i - 1, HZ] += h2 + m * r2
        Ic[i - 1, IXX] += B[0, 0] + diag - (2.0 * h0 * r0 + m * r0 * r0)
        Ic[i - 1, IYY] += B[1, 1] + diag - (2.0 * h1 * r1 + m * r1 * r1)
        Ic[i - 1, IZZ] += B[2, 2] + diag - (2.0 * h2 * r2 + m * r2 * r2)
        Ic[i - 1, IXY] += B[0, 1] - (h0 * r1 + r0 * h1 + m * r0 * r1)
        Ic[i - 1, IXZ] += B[0, 2] - (h0 * r2 + r0 * h2 + m * r0 * r2)
        Ic[i - 1, IYZ] += B[1, 2] - (h1 * r2 + r1 * h2 + m * r1 * r2)
    for i in range(n):
        off = 0 if kin.joint_type[i] != PRISMATIC else 3
        for k in range(6):
            S[0, k] = 0.0
        S[0, off], S[0, off + 1], S[0, off + 2] = s[i, 0], s[i, 1], s[i, 2]
        _apply_composite(Ic, i, S, F)
        M[i, i] = (
            s[i, 0] * F[0, off]
            + s[i, 1] * F[0, off + 1]
            + s[i, 2] * F[0, off + 2]
            + plant[_joint(i) + ARMATURE]
        )
        for j in range(i, 0, -1):
            # F to body j-1's coordinates
            r0, r1, r2 = r[j, 0], r[j, 1], r[j, 2]
            ef0 = E[j, 0, 0] * F[0, 3] + E[j, 0, 1] * F[0, 4] + E[j, 0, 2] * F[0, 5]
            ef1 = E[j, 1, 0] * F[0, 3] + E[j, 1, 1] * F[0, 4] + E[j, 1, 2] * F[0, 5]
            ef2 = E[j, 2, 0] * F[0, 3] + E[j, 2, 1] * F[0, 4] + E[j, 2, 2] * F[0, 5]
            n0 = E[j, 0, 0] * F[0, 0] + E[j, 0, 1] * F[0, 1] + E[j, 0, 2] * F[0, 2] + (r1 * ef2 - r2 * ef1)
            n1 = E[j, 1, 0] * F[0, 0] + E[j, 1, 1] * F[0, 1] + E[j, 1, 2] * F[0, 2] + (r2 * ef0 - r0 * ef2)
            n2 = E[j, 2, 0] * F[0, 0] + E[j, 2, 1] * F[0, 1] + E[j, 2, 2] * F[0, 2] + (r0 * ef1 - r1 * ef0)
            F[0, 0], F[0, 1], F[0, 2], F[0, 3], F[0, 4], F[0, 5] = n0, n1, n2, ef0, ef1, ef2
            o = 0 if kin.joint_type[j - 1] != PRISMATIC else 3
            value = s[j - 1, 0] * F[0, o] + s[j - 1, 1] * F[0, o + 1] + s[j - 1, 2] * F[0, o + 2]
            M[i, j - 1] = value
            M[j - 1, i] = value


@njit(cache=True, inline="always")
def cholesky_solve(M: np.ndarray, L: np.ndarray, b: np.ndarray, x: np.ndarray) -> bool:
    """x = M^-1 b for a symmetric positive definite M (L: its factor, written); False if M is
    not positive definite."""
    n = M.shape[0]
    for j in range(n):
        s = M[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            s = M[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / d
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return True


@njit(cache=True, inline="always")
def disturbance(kin: Kinematics, plant: np.ndarray, t: float, fr: Frames, out: np.ndarray) -> None:
    """tau_a(t): A sin(w t) per joint, or per task axis mapped by J^T (body_poses first)."""
    n = kin.joint_type.shape[0]
    s = math.sin(plant[C_DIST_W] * t)
    if plant[C_DIST_TASK] != 0.0:
        task_frame(kin, fr)
        jacobian6(kin, fr)
        m = kin.axes.shape[0]
        for j in range(n):
            acc = 0.0
            for i in range(m):
                acc += fr.J6[kin.axes[i], j] * (plant[_joint(i) + DIST_AMP] * s)
            out[j] = acc
    else:
        for j in range(n):
            out[j] = plant[_joint(j) + DIST_AMP] * s


@njit(cache=True)
def forward_dynamics(
    kin: Kinematics,
    plant: np.ndarray,
    t: float,
    q: np.ndarray,
    qd: np.ndarray,
    tau: np.ndarray,
    qdd: np.ndarray,
    fr: Frames,
    dyn: Dynamics,
) -> None:
    """q'' = M^-1 (tau - C q' - G - f - s tau_a); NaN where M is not positive definite."""
    n = kin.joint_type.shape[0]
    body_poses(kin, q, fr)
    rnea(kin, plant, qd, dyn.zero, fr, dyn, dyn.bias)
    crba(kin, plant, fr, dyn)
    disturbance(kin, plant, t, fr, dyn.rhs)
    sgn, eps = plant[C_DIST_SIGN], plant[C_FEPS]
    for j in range(n):
        jf = _joint(j)
        f = plant[jf + VISCOUS] * qd[j] + plant[jf + COULOMB] * sign(qd[j], eps)
        dyn.rhs[j] = tau[j] - dyn.bias[j] - f - sgn * dyn.rhs[j]
    if not cholesky_solve(dyn.M, dyn.L, dyn.rhs, qdd):
        for j in range(n):
            qdd[j] = math.nan
