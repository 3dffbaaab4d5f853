"""Warp kernels of the FEM solver: per-tet energy, gradient and tangent, gathers and reductions.

Every kernel works on the concatenation of one or more tissues (a batch): tets, nodes and matrix
blocks carry a tissue index, per-tissue scalars (material, step length, flags) sit in small
arrays indexed by it. Sums over elements are gathers over precomputed incidence lists, never
atomics, so results are deterministic and a tissue gives the same bits alone or in a batch.

Kinematics use the displacement gradient H = grad(u) = Du Dm^-1 rather than F = I + H, so that
strain measures (E = (H + H^T + H^T H)/2, J - 1) carry no cancellation at small strain in float32.
The tangent of the isotropic hyperelastic models comes from the analytic eigensystem of
dP/dF (Smith, de Goes and Kim, "Analytic eigensystems for isotropic distortion energies",
2019): three scaling modes from the 3x3 Hessian in the principal stretches, and a twist and a
flip mode per pair of stretches, with closed-form eigenvalues for StVK and both Neo-Hookean
models. Clamping these nine eigenvalues at zero projects each element Hessian to the
nearest positive semidefinite one, which keeps Newton's direction a descent direction when StVK
is compressed.

The log-barrier Neo-Hookean is only defined for det F > 0; below `LOG_MIN_JACOBIAN` (and for
inverted tets) its energy is +inf and the tet contributes no force or stiffness, so the line
search (which rejects non-finite energies) never steps there and no NaN can arise from ln J,
1/J or the 1/s_i^2 of its tangent in float32.
"""

from __future__ import annotations

import warp as wp

wp.set_module_options({"enable_backward": False})

mat43 = wp.types.matrix(shape=(4, 3), dtype=float)

MODEL_LINEAR = wp.constant(0)
MODEL_STVK = wp.constant(1)
MODEL_NEOHOOKEAN = wp.constant(2)
MODEL_NEOHOOKEAN_LOG = wp.constant(3)
# det F at or below which the log-barrier energy counts as infinite (W is already ~40 lam at
# 1e-4; near 1e-6 float32 starts to lose its stress and tangent).
LOG_MIN_JACOBIAN = wp.constant(1.0e-6)


# --------------------------------------------------------------------------- kinematics
@wp.func
def shape_gradient(dm_inv: wp.mat33, a: int) -> wp.vec3:
    """Gradient of the barycentric coordinate of local node `a` with respect to rest position."""
    if a == 0:
        return -(dm_inv[0] + dm_inv[1] + dm_inv[2])
    return dm_inv[a - 1]


@wp.func
def displacement_gradient(
    u0: wp.vec3, u1: wp.vec3, u2: wp.vec3, u3: wp.vec3, dm_inv: wp.mat33
) -> wp.mat33:
    return wp.matrix_from_cols(u1 - u0, u2 - u0, u3 - u0) * dm_inv


@wp.func
def ddot(a: wp.mat33, b: wp.mat33) -> float:
    """Frobenius product a:b."""
    return wp.ddot(a, b)


@wp.func
def cofactor(m: wp.mat33) -> wp.mat33:
    """cof(m) = d det(m) / dm, built from cross products of the columns."""
    c0 = wp.vec3(m[0, 0], m[1, 0], m[2, 0])
    c1 = wp.vec3(m[0, 1], m[1, 1], m[2, 1])
    c2 = wp.vec3(m[0, 2], m[1, 2], m[2, 2])
    return wp.matrix_from_cols(wp.cross(c1, c2), wp.cross(c2, c0), wp.cross(c0, c1))


@wp.func
def det_minus_one(h: wp.mat33) -> float:
    """det(I + h) - 1 without cancellation: tr h + (tr(h)^2 - tr(h h))/2 + det h."""
    tr = wp.trace(h)
    return tr + 0.5 * (tr * tr - wp.trace(h * h)) + wp.determinant(h)


@wp.func
def det_increment(f: wp.mat33, dh: wp.mat33) -> float:
    """det(f + dh) - det(f) = cof(f):dh + f:cof(dh) + det(dh), exact for 3x3."""
    return ddot(cofactor(f), dh) + ddot(f, cofactor(dh)) + wp.determinant(dh)


@wp.func
def green_strain(h: wp.mat33) -> wp.mat33:
    return 0.5 * (h + wp.transpose(h) + wp.transpose(h) * h)


@wp.func
def log1p(x: float) -> float:
    """ln(1 + x), accurate for small x: the rounding error of 1 + x cancels in the ratio."""
    y = 1.0 + x
    if y == 1.0:
        return x
    return wp.log(y) * (x / (y - 1.0))


@wp.func
def x_minus_log1p(x: float) -> float:
    """x - ln(1 + x) >= 0 without cancellation: its Taylor series (to x^8) for |x| < 0.1."""
    if wp.abs(x) >= 0.1:
        return x - log1p(x)
    p = -1.0 / 8.0
    p = 1.0 / 7.0 + x * p
    p = -1.0 / 6.0 + x * p
    p = 1.0 / 5.0 + x * p
    p = -1.0 / 4.0 + x * p
    p = 1.0 / 3.0 + x * p
    p = -1.0 / 2.0 + x * p
    return -x * x * p


@wp.func
def det_minus_one_minus_trace(h: wp.mat33) -> float:
    """det(I + h) - 1 - tr h = (tr(h)^2 - tr(h h))/2 + det h: det F beyond first order in h."""
    tr = wp.trace(h)
    return 0.5 * (tr * tr - wp.trace(h * h)) + wp.determinant(h)


# --------------------------------------------------------------------------- energies
@wp.func
def log_energy_density(mu: float, lam: float, h: wp.mat33) -> float:
    """W = mu/2 (I1 - 3) - mu ln J + lam/2 (ln J)^2, written as a sum of second-order terms:
    mu/2 h:h - mu (J - 1 - tr h) + mu (J - 1 - ln J) + lam/2 (ln J)^2."""
    jm1 = det_minus_one(h)
    if 1.0 + jm1 <= LOG_MIN_JACOBIAN:
        return wp.inf
    ln_j = log1p(jm1)
    return (
        0.5 * mu * ddot(h, h)
        - mu * det_minus_one_minus_trace(h)
        + mu * x_minus_log1p(jm1)
        + 0.5 * lam * ln_j * ln_j
    )


@wp.func
def log_energy_increment(mu: float, lam: float, h: wp.mat33, dh: wp.mat33) -> float:
    """W(h + dh) - W(h) of the log-barrier model, from ln J' - ln J = ln(1 + dJ / J)."""
    f = wp.identity(n=3, dtype=float) + h
    jm1 = det_minus_one(h)
    jac = 1.0 + jm1
    dj = det_increment(f, dh)
    if jac <= LOG_MIN_JACOBIAN or jac + dj <= LOG_MIN_JACOBIAN:
        return wp.inf
    ln_j = log1p(jm1)
    dl = log1p(dj / jac)
    dic = 2.0 * ddot(f, dh) + ddot(dh, dh)
    return 0.5 * mu * dic - mu * dl + 0.5 * lam * dl * (2.0 * ln_j + dl)


@wp.func
def log_first_piola(mu: float, lam: float, h: wp.mat33) -> wp.mat33:
    """P = mu (F - F^-T) + lam ln J F^-T with F^-T = cof(F) / J; J F - cof F is expanded in h
    (h + h^T - cof h + (J - 1) h + (J - 1 - tr h) I) so that small strains keep their digits."""
    ident = wp.identity(n=3, dtype=float)
    jm1 = det_minus_one(h)
    jac = 1.0 + jm1
    if jac <= LOG_MIN_JACOBIAN:
        return wp.mat33()
    dev = h + wp.transpose(h) - cofactor(h) + jm1 * h + det_minus_one_minus_trace(h) * ident
    return (mu * dev + lam * log1p(jm1) * cofactor(ident + h)) / jac


@wp.func
def energy_density(model: int, mu: float, lam: float, h: wp.mat33) -> float:
    if model == MODEL_LINEAR:
        eps = 0.5 * (h + wp.transpose(h))
        tr = wp.trace(eps)
        return mu * ddot(eps, eps) + 0.5 * lam * tr * tr
    if model == MODEL_STVK:
        e = green_strain(h)
        tr = wp.trace(e)
        return mu * ddot(e, e) + 0.5 * lam * tr * tr
    if model == MODEL_NEOHOOKEAN_LOG:
        return log_energy_density(mu, lam, h)
    lam_s = lam + mu
    jm1 = det_minus_one(h)
    ic_m3 = 2.0 * wp.trace(h) + ddot(h, h)
    return 0.5 * mu * ic_m3 - mu * jm1 + 0.5 * lam_s * jm1 * jm1


@wp.func
def energy_increment(model: int, mu: float, lam: float, h: wp.mat33, dh: wp.mat33) -> float:
    """W(h + dh) - W(h), expanded so that a small increment keeps its relative precision."""
    ident = wp.identity(n=3, dtype=float)
    f = ident + h
    if model == MODEL_LINEAR:
        eps = 0.5 * (h + wp.transpose(h))
        de = 0.5 * (dh + wp.transpose(dh))
        tr = wp.trace(eps)
        dtr = wp.trace(de)
        return mu * (2.0 * ddot(eps, de) + ddot(de, de)) + 0.5 * lam * dtr * (2.0 * tr + dtr)
    if model == MODEL_STVK:
        e = green_strain(h)
        de = 0.5 * (wp.transpose(f) * dh + wp.transpose(dh) * f + wp.transpose(dh) * dh)
        tr = wp.trace(e)
        dtr = wp.trace(de)
        return mu * (2.0 * ddot(e, de) + ddot(de, de)) + 0.5 * lam * dtr * (2.0 * tr + dtr)
    if model == MODEL_NEOHOOKEAN_LOG:
        return log_energy_increment(mu, lam, h, dh)
    lam_s = lam + mu
    jm1 = det_minus_one(h)
    dj = det_increment(f, dh)
    dic = 2.0 * ddot(f, dh) + ddot(dh, dh)
    return 0.5 * mu * dic - mu * dj + 0.5 * lam_s * dj * (2.0 * jm1 + dj)


@wp.func
def first_piola(model: int, mu: float, lam: float, h: wp.mat33) -> wp.mat33:
    ident = wp.identity(n=3, dtype=float)
    if model == MODEL_LINEAR:
        eps = 0.5 * (h + wp.transpose(h))
        return 2.0 * mu * eps + lam * wp.trace(eps) * ident
    if model == MODEL_STVK:
        e = green_strain(h)
        s = 2.0 * mu * e + lam * wp.trace(e) * ident
        return (ident + h) * s
    if model == MODEL_NEOHOOKEAN_LOG:
        return log_first_piola(mu, lam, h)
    # mu (F - cof F) rewritten in h: cof(I + h) = I + tr(h) I - h^T + cof(h).
    lam_s = lam + mu
    jm1 = det_minus_one(h)
    dev = h + wp.transpose(h) - wp.trace(h) * ident - cofactor(h)
    return mu * dev + lam_s * jm1 * cofactor(ident + h)


# --------------------------------------------------------------------------- tangent
@wp.func
def rotated_block(ha: wp.vec3, hb: wp.vec3, a: wp.mat33, s: wp.vec3, t: wp.vec3) -> wp.mat33:
    """Block (a, b) of the element tangent in the singular frames, before rotation by U.

    `a` is the (projected) 3x3 Hessian in the principal stretches; s[k], t[k] are half the sum
    and half the difference of the flip and twist eigenvalues of the stretch pair without k.
    """
    k00 = ha[0] * a[0, 0] * hb[0] + s[1] * ha[2] * hb[2] + s[2] * ha[1] * hb[1]
    k11 = ha[1] * a[1, 1] * hb[1] + s[0] * ha[2] * hb[2] + s[2] * ha[0] * hb[0]
    k22 = ha[2] * a[2, 2] * hb[2] + s[0] * ha[1] * hb[1] + s[1] * ha[0] * hb[0]
    k01 = ha[0] * a[0, 1] * hb[1] + t[2] * ha[1] * hb[0]
    k10 = ha[1] * a[1, 0] * hb[0] + t[2] * ha[0] * hb[1]
    k02 = ha[0] * a[0, 2] * hb[2] + t[1] * ha[2] * hb[0]
    k20 = ha[2] * a[2, 0] * hb[0] + t[1] * ha[0] * hb[2]
    k12 = ha[1] * a[1, 2] * hb[2] + t[0] * ha[2] * hb[1]
    k21 = ha[2] * a[2, 1] * hb[1] + t[0] * ha[1] * hb[2]
    return wp.mat33(k00, k01, k02, k10, k11, k12, k20, k21, k22)


@wp.func
def filter_eigenvalue(lam: float, mode: int) -> float:
    """Mode 1 clamps a negative eigenvalue to zero, mode 2 flips its sign."""
    if mode == 2:
        return wp.abs(lam)
    return wp.max(lam, 0.0)


@wp.func
def filter_psd(a: wp.mat33, mode: int) -> wp.mat33:
    q, d = wp.eig3(a)
    dp = wp.vec3(
        filter_eigenvalue(d[0], mode), filter_eigenvalue(d[1], mode), filter_eigenvalue(d[2], mode)
    )
    return q * wp.diag(dp) * wp.transpose(q)


@wp.kernel
def eval_elements(
    u: wp.array(dtype=wp.vec3),
    tets: wp.array(dtype=wp.vec4i),
    dm_inv: wp.array(dtype=wp.mat33),
    vol: wp.array(dtype=float),
    tet_tissue: wp.array(dtype=int),
    tissue_model: wp.array(dtype=int),
    tissue_mu: wp.array(dtype=float),
    tissue_lam: wp.array(dtype=float),
    tissue_project: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    tissue_tangent: wp.array(dtype=int),
    energy: wp.array(dtype=float),
    noise_sq: wp.array(dtype=float),
    jac: wp.array(dtype=float),
    grad: wp.array(dtype=wp.vec3),
    kblocks: wp.array(dtype=wp.mat33),
):
    """Energy, det F, nodal energy gradients (4 per tet), the squared size of the force noise
    that float32 displacements imply, and, where the tissue asks for it, 16 tangent blocks."""
    e = wp.tid()
    ts = tet_tissue[e]
    if tissue_active[ts] == 0:
        return
    model = tissue_model[ts]
    mu = tissue_mu[ts]
    lam = tissue_lam[ts]
    tet = tets[e]
    dmi = dm_inv[e]
    v0 = vol[e]
    h = displacement_gradient(u[tet[0]], u[tet[1]], u[tet[2]], u[tet[3]], dmi)
    ident = wp.identity(n=3, dtype=float)
    energy[e] = v0 * energy_density(model, mu, lam, h)
    jm1 = det_minus_one(h)
    jac[e] = 1.0 + jm1
    p = first_piola(model, mu, lam, h)
    gsq = 0.0
    umax = 0.0
    for a in range(4):
        ga = shape_gradient(dmi, a)
        grad[e * 4 + a] = v0 * (p * ga)
        gsq += wp.dot(ga, ga)
        umax = wp.max(umax, wp.length(u[tet[a]]))
    # Forces that float32 rounding of the displacements (relative 2^-24) alone would cause.
    noise = v0 * (2.0 * mu + lam) * gsq * umax * 6.0e-8
    noise_sq[e] = noise * noise
    if tissue_tangent[ts] == 0:
        return

    if model == MODEL_LINEAR:
        for a in range(4):
            ga = shape_gradient(dmi, a)
            for b in range(a, 4):
                gb = shape_gradient(dmi, b)
                blk = mu * wp.dot(ga, gb) * ident + mu * wp.outer(gb, ga) + lam * wp.outer(ga, gb)
                kblocks[e * 16 + a * 4 + b] = v0 * blk
                if b != a:
                    kblocks[e * 16 + b * 4 + a] = v0 * wp.transpose(blk)
        return

    if model == MODEL_NEOHOOKEAN_LOG and 1.0 + jm1 <= LOG_MIN_JACOBIAN:
        for k in range(16):
            kblocks[e * 16 + k] = wp.mat33()
        return

    f = ident + h
    uu, sig, vv = wp.svd3(f)
    hess = wp.mat33()
    flip = wp.vec3()
    twist = wp.vec3()
    if model == MODEL_STVK:
        # Psi(s) = mu/4 sum (s_i^2 - 1)^2 + lam/8 (sum s_i^2 - 3)^2, with sum s_i^2 - 3 = 2 tr E.
        tre = wp.trace(green_strain(h))
        for i in range(3):
            for j in range(3):
                hij = lam * sig[i] * sig[j]
                if i == j:
                    hij = hij + mu * (3.0 * sig[i] * sig[i] - 1.0) + lam * tre
                hess[i, j] = hij
        for k in range(3):
            i = (k + 1) % 3
            j = (k + 2) % 3
            base = lam * tre - mu
            sq = sig[i] * sig[i] + sig[j] * sig[j]
            flip[k] = mu * (sq + sig[i] * sig[j]) + base
            twist[k] = mu * (sq - sig[i] * sig[j]) + base
    elif model == MODEL_NEOHOOKEAN_LOG:
        # Psi(s) = mu/2 (sum s_i^2 - 3) - mu ln J + lam/2 (ln J)^2: dPsi/ds_i = mu s_i + c / s_i
        # with c = lam ln J - mu; the pair eigenvalues (g_i -+ g_j) / (s_i -+ s_j) are then
        # mu -+ c / (s_i s_j), smooth at repeated stretches.
        c = lam * log1p(jm1) - mu
        for i in range(3):
            for j in range(3):
                if i == j:
                    hess[i, j] = mu + (lam - c) / (sig[i] * sig[i])
                else:
                    hess[i, j] = lam / (sig[i] * sig[j])
        for k in range(3):
            pair = c / (sig[(k + 1) % 3] * sig[(k + 2) % 3])
            flip[k] = mu - pair
            twist[k] = mu + pair
    else:
        # Psi(s) = mu/2 (sum s_i^2 - 3) - mu (J - 1) + lam'/2 (J - 1)^2, J = s0 s1 s2.
        lam_s = lam + mu
        c = lam_s * jm1 - mu
        for i in range(3):
            for j in range(3):
                if i == j:
                    o = (i + 1) % 3
                    q = (i + 2) % 3
                    hess[i, j] = mu + lam_s * sig[o] * sig[o] * sig[q] * sig[q]
                else:
                    k = 3 - i - j
                    hess[i, j] = lam_s * sig[i] * sig[j] * sig[k] * sig[k] + c * sig[k]
        for k in range(3):
            flip[k] = mu - c * sig[k]
            twist[k] = mu + c * sig[k]
    mode = tissue_project[ts]
    if mode != 0:
        hess = filter_psd(hess, mode)
        for k in range(3):
            flip[k] = filter_eigenvalue(flip[k], mode)
            twist[k] = filter_eigenvalue(twist[k], mode)
    s = 0.5 * (flip + twist)
    t = 0.5 * (flip - twist)
    vt = wp.transpose(vv)
    hv = mat43()
    for a in range(4):
        hv[a] = vt * shape_gradient(dmi, a)
    ut = wp.transpose(uu)
    # The tangent is symmetric: block (b, a) is the transpose of block (a, b).
    for a in range(4):
        for b in range(a, 4):
            kb = v0 * (uu * rotated_block(hv[a], hv[b], hess, s, t) * ut)
            kblocks[e * 16 + a * 4 + b] = kb
            if b != a:
                kblocks[e * 16 + b * 4 + a] = wp.transpose(kb)


@wp.kernel
def eval_increment(
    u: wp.array(dtype=wp.vec3),
    d: wp.array(dtype=wp.vec3),
    tets: wp.array(dtype=wp.vec4i),
    dm_inv: wp.array(dtype=wp.mat33),
    vol: wp.array(dtype=float),
    tet_tissue: wp.array(dtype=int),
    tissue_model: wp.array(dtype=int),
    tissue_mu: wp.array(dtype=float),
    tissue_lam: wp.array(dtype=float),
    tissue_step: wp.array(dtype=float),
    tissue_active: wp.array(dtype=int),
    d_energy: wp.array(dtype=float),
    d_energy_abs: wp.array(dtype=float),
    jac_new: wp.array(dtype=float),
):
    """Energy change and new det F of each tet when u moves to u + step * d."""
    e = wp.tid()
    ts = tet_tissue[e]
    if tissue_active[ts] == 0:
        return
    model = tissue_model[ts]
    tet = tets[e]
    dmi = dm_inv[e]
    step = tissue_step[ts]
    h = displacement_gradient(u[tet[0]], u[tet[1]], u[tet[2]], u[tet[3]], dmi)
    dh = step * displacement_gradient(d[tet[0]], d[tet[1]], d[tet[2]], d[tet[3]], dmi)
    dw = vol[e] * energy_increment(model, tissue_mu[ts], tissue_lam[ts], h, dh)
    d_energy[e] = dw
    d_energy_abs[e] = wp.abs(dw)
    ident = wp.identity(n=3, dtype=float)
    jac_new[e] = 1.0 + det_minus_one(h) + det_increment(ident + h, dh)


# --------------------------------------------------------------------------- gathers
@wp.kernel
def gather_forces(
    node_ptr: wp.array(dtype=int),
    node_src: wp.array(dtype=int),
    grad: wp.array(dtype=wp.vec3),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    f_ext: wp.array(dtype=wp.vec3),
    constrained: wp.array(dtype=int),
    f_int: wp.array(dtype=wp.vec3),
    resid: wp.array(dtype=wp.vec3),
):
    """Internal force (energy gradient) per node and the residual on free nodes (zero else)."""
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0:
        return
    acc = wp.vec3()
    for k in range(node_ptr[n], node_ptr[n + 1]):
        acc += grad[node_src[k]]
    f_int[n] = acc
    if constrained[n] == 0:
        resid[n] = acc - f_ext[n]
    else:
        resid[n] = wp.vec3()


@wp.kernel
def gather_blocks(
    block_row: wp.array(dtype=int),
    block_col: wp.array(dtype=int),
    blk_ptr: wp.array(dtype=int),
    blk_src: wp.array(dtype=int),
    kblocks: wp.array(dtype=wp.mat33),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    constrained: wp.array(dtype=int),
    values: wp.array(dtype=wp.mat33),
):
    """Sum element blocks into the BSR matrix; rows and columns of constrained nodes become
    identity (diagonal) or zero, so the matrix stays symmetric."""
    k = wp.tid()
    r = block_row[k]
    if tissue_active[node_tissue[r]] == 0:
        return
    c = block_col[k]
    if constrained[r] != 0 or constrained[c] != 0:
        if r == c:
            values[k] = wp.identity(n=3, dtype=float)
        else:
            values[k] = wp.mat33()
        return
    acc = wp.mat33()
    for i in range(blk_ptr[k], blk_ptr[k + 1]):
        acc += kblocks[blk_src[i]]
    values[k] = acc


@wp.kernel
def element_matvec(
    node_ptr: wp.array(dtype=int),
    node_src: wp.array(dtype=int),
    tets: wp.array(dtype=wp.vec4i),
    kblocks: wp.array(dtype=wp.mat33),
    x: wp.array(dtype=wp.vec3),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    y: wp.array(dtype=wp.vec3),
):
    """y = K x with the unconstrained element tangents, as a gather over incident tets."""
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0:
        return
    acc = wp.vec3()
    for k in range(node_ptr[n], node_ptr[n + 1]):
        src = node_src[k]
        e = src // 4
        a = src - 4 * e
        tet = tets[e]
        for b in range(4):
            acc += kblocks[e * 16 + a * 4 + b] * x[tet[b]]
    y[n] = acc


# --------------------------------------------------------------------------- Newton vectors
@wp.kernel
def newton_rhs(
    resid: wp.array(dtype=wp.vec3),
    k_jump: wp.array(dtype=wp.vec3),
    constrained: wp.array(dtype=int),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    rhs: wp.array(dtype=wp.vec3),
):
    """-r - K_fc d_c on free nodes of active tissues, zero elsewhere."""
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0 or constrained[n] != 0:
        rhs[n] = wp.vec3()
    else:
        rhs[n] = -resid[n] - k_jump[n]


@wp.kernel
def constrained_jump(
    target: wp.array(dtype=wp.vec3),
    u: wp.array(dtype=wp.vec3),
    constrained: wp.array(dtype=int),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    jump: wp.array(dtype=wp.vec3),
):
    """target - u on constrained nodes, zero on free ones."""
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0:
        return
    if constrained[n] != 0:
        jump[n] = target[n] - u[n]
    else:
        jump[n] = wp.vec3()


@wp.kernel
def add_jump(
    x: wp.array(dtype=wp.vec3),
    jump: wp.array(dtype=wp.vec3),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    d: wp.array(dtype=wp.vec3),
):
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0:
        return
    d[n] = x[n] + jump[n]


@wp.kernel
def snap_constrained(
    target: wp.array(dtype=wp.vec3),
    constrained: wp.array(dtype=int),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    u: wp.array(dtype=wp.vec3),
):
    """Put constrained nodes exactly on their targets (after a full step reached them)."""
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0 or constrained[n] == 0:
        return
    u[n] = target[n]


@wp.kernel
def axpy_per_tissue(
    u: wp.array(dtype=wp.vec3),
    d: wp.array(dtype=wp.vec3),
    node_tissue: wp.array(dtype=int),
    tissue_step: wp.array(dtype=float),
    tissue_active: wp.array(dtype=int),
    out: wp.array(dtype=wp.vec3),
):
    """out = u + s * d, with s the node's tissue's scalar (a step length or load fraction)."""
    n = wp.tid()
    ts = node_tissue[n]
    if tissue_active[ts] == 0:
        return
    out[n] = u[n] + tissue_step[ts] * d[n]


@wp.kernel
def scaled_difference(
    a: wp.array(dtype=wp.vec3),
    b: wp.array(dtype=wp.vec3),
    node_tissue: wp.array(dtype=int),
    tissue_scale: wp.array(dtype=float),
    tissue_active: wp.array(dtype=int),
    out: wp.array(dtype=wp.vec3),
):
    n = wp.tid()
    ts = node_tissue[n]
    if tissue_active[ts] == 0:
        return
    out[n] = tissue_scale[ts] * (a[n] - b[n])


@wp.kernel
def masked_copy(
    src: wp.array(dtype=wp.vec3),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    dst: wp.array(dtype=wp.vec3),
):
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0:
        return
    dst[n] = src[n]


@wp.kernel
def state_measures(
    resid: wp.array(dtype=wp.vec3),
    f_int: wp.array(dtype=wp.vec3),
    f_ext: wp.array(dtype=wp.vec3),
    jump: wp.array(dtype=wp.vec3),
    u: wp.array(dtype=wp.vec3),
    constrained: wp.array(dtype=int),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    out: wp.array2d(dtype=float),
):
    """Per-node terms of per-tissue sums: |r_free|^2, |reaction|^2, |f_ext|^2, |jump|^2, f.u."""
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0:
        for k in range(5):
            out[k, n] = 0.0
        return
    r = resid[n]
    out[0, n] = wp.dot(r, r)
    if constrained[n] != 0:
        react = f_int[n] - f_ext[n]
        out[1, n] = wp.dot(react, react)
    else:
        out[1, n] = 0.0
    fe = f_ext[n]
    out[2, n] = wp.dot(fe, fe)
    out[3, n] = wp.dot(jump[n], jump[n])
    out[4, n] = wp.dot(fe, u[n])


@wp.kernel
def direction_measures(
    resid: wp.array(dtype=wp.vec3),
    f_ext: wp.array(dtype=wp.vec3),
    d: wp.array(dtype=wp.vec3),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    out: wp.array2d(dtype=float),
):
    """Per-node terms of r.d (slope of Pi along d on free nodes) and f_ext.d."""
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0:
        out[0, n] = 0.0
        out[1, n] = 0.0
        return
    out[0, n] = wp.dot(resid[n], d[n])
    out[1, n] = wp.dot(f_ext[n], d[n])


# --------------------------------------------------------------------------- contact
# Gaps are measured from the rest state, whose gap (plane and height field), grid cell and
# position in it are computed once in float64 (`Engine.set_obstacles`): a gap formed from the
# absolute position X + u (coordinates of several cm, float32 spacing 2-4e-9 m) and the
# absolute surface height lost ~1e-9 m to cancellation, and the penalty force k g with it
# (k ~ 1e5 N/m: ~1e-4 N, the weight of a node) -- a phantom draped over the capsule could not
# balance its weight at rest. Measured from rest, the gap keeps the relative precision of u.
@wp.struct
class ContactGeometry:
    """Per-node penalty stiffnesses, per-tissue plane and height-field obstacles, and each
    node's rest gaps and height-field cell (`Engine.set_obstacles`)."""

    k_node: wp.array(dtype=float)
    plane_on: wp.array(dtype=int)
    plane_n: wp.array(dtype=wp.vec3)
    hf_off: wp.array(dtype=int)
    hf_nx: wp.array(dtype=int)
    hf_ny: wp.array(dtype=int)
    hf_dx: wp.array(dtype=float)
    hf_vals: wp.array(dtype=float)
    rest_gap: wp.array(dtype=wp.vec2)
    rest_cell: wp.array(dtype=wp.vec2i)
    rest_frac: wp.array(dtype=wp.vec2)
    rest_on: wp.array(dtype=int)


@wp.func
def height_field(geo: ContactGeometry, ts: int, n: int, u: wp.vec3) -> wp.vec4:
    """(on the grid: 1 or 0, dh, dh/dx, dh/dy) of tissue `ts`'s bilinear height field at
    X + u, where node n's rest position X lies in grid cell `cell` at fractional position
    `frac`; dh = h(X + u) - h(X) when X is on the grid (`rest_on`), else h(X + u) itself."""
    cell = geo.rest_cell[n]
    frac = geo.rest_frac[n]
    rest_on = geo.rest_on[n]
    off = geo.hf_off[ts]
    nx = geo.hf_nx[ts]
    ny = geo.hf_ny[ts]
    dx = geo.hf_dx[ts]
    vals = geo.hf_vals
    sx = u[0] / dx
    sy = u[1] / dx
    fx = frac[0] + sx
    fy = frac[1] + sy
    ox = wp.floor(fx)
    oy = wp.floor(fy)
    i = cell[0] + int(ox)
    j = cell[1] + int(oy)
    tx = fx - ox
    ty = fy - oy
    if i == nx - 1 and tx == 0.0:  # the grid's upper edges belong to its last cells
        i = nx - 2
        tx = 1.0
    if j == ny - 1 and ty == 0.0:
        j = ny - 2
        ty = 1.0
    if i < 0 or j < 0 or i > nx - 2 or j > ny - 2:
        return wp.vec4()
    h00 = vals[off + i * ny + j]
    a = vals[off + (i + 1) * ny + j] - h00
    b = vals[off + i * ny + j + 1] - h00
    c = vals[off + (i + 1) * ny + j + 1] - h00 - a - b
    hx = (a + c * ty) / dx
    hy = (b + c * tx) / dx
    if rest_on == 0:
        return wp.vec4(1.0, h00 + a * tx + b * ty + c * tx * ty, hx, hy)
    if i == cell[0] and j == cell[1]:
        # In the rest cell: the bilinear difference from the shift itself (no cancellation).
        dh = a * sx + b * sy + c * (frac[0] * sy + frac[1] * sx + sx * sy)
        return wp.vec4(1.0, dh, hx, hy)
    # Another cell: both heights relative to the rest cell's first corner.
    r = vals[off + cell[0] * ny + cell[1]]
    a0 = vals[off + (cell[0] + 1) * ny + cell[1]] - r
    b0 = vals[off + cell[0] * ny + cell[1] + 1] - r
    c0 = vals[off + (cell[0] + 1) * ny + cell[1] + 1] - r - a0 - b0
    h_rest = a0 * frac[0] + b0 * frac[1] + c0 * frac[0] * frac[1]
    dh = (h00 - r) + a * tx + b * ty + c * tx * ty - h_rest
    return wp.vec4(1.0, dh, hx, hy)


@wp.func
def penalty_increment(g0: float, dg: float) -> float:
    """min(g0 + dg, 0)^2 - min(g0, 0)^2, from dg itself where both are in contact (so that a
    small step keeps its relative precision)."""
    gm0 = wp.min(g0, 0.0)
    gm1 = wp.min(g0 + dg, 0.0)
    diff = gm1 - gm0
    if g0 < 0.0 and g0 + dg < 0.0:
        diff = dg
    return diff * (gm1 + gm0)


@wp.kernel
def eval_contact(
    u: wp.array(dtype=wp.vec3),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    constrained: wp.array(dtype=int),
    geo: ContactGeometry,
    resid: wp.array(dtype=wp.vec3),
    force: wp.array(dtype=wp.vec3),
    stiff: wp.array(dtype=wp.mat33),
    energy: wp.array(dtype=float),
):
    """Penalty energy, force on the tissue and Hessian block of each free node; the energy
    gradient is added to the residual. A gap of exactly zero counts as in contact for the
    Hessian (energy and force are zero there), so a tissue resting on the obstacle (every
    rest node within `tolerance` of it has gap 0 at rest) feels its stiffness from the first
    step: without it the first Newton step at rest is the unsupported sag (cm), which the
    line search cannot shorten to the um the tissue really moves. `geo.rest_gap` holds each
    node's plane and height-field gap at rest (less its rest offset; the height field's with
    h(X) only where X is on the grid, see `height_field`)."""
    n = wp.tid()
    ts = node_tissue[n]
    if tissue_active[ts] == 0:
        return
    k = geo.k_node[n]
    if constrained[n] != 0 or k == 0.0:
        force[n] = wp.vec3()
        stiff[n] = wp.mat33()
        energy[n] = 0.0
        return
    un = u[n]
    e = 0.0
    g = wp.vec3()
    kk = wp.mat33()
    g0 = geo.rest_gap[n]
    if geo.plane_on[ts] != 0:
        nrm = geo.plane_n[ts]
        gp = g0[0] + wp.dot(nrm, un)
        if gp <= 0.0:
            e += gp * gp
            g += gp * nrm
            kk += wp.outer(nrm, nrm)
    if geo.hf_nx[ts] > 0:
        hf = height_field(geo, ts, n, un)
        gh = g0[1] + un[2] - hf[1]
        if hf[0] > 0.0 and gh <= 0.0:
            dg = wp.vec3(-hf[2], -hf[3], 1.0)
            e += gh * gh
            g += gh * dg
            kk += wp.outer(dg, dg)
    energy[n] = 0.5 * k * e
    force[n] = -k * g
    stiff[n] = k * kk
    resid[n] = resid[n] + k * g


@wp.kernel
def contact_increment(
    u: wp.array(dtype=wp.vec3),
    d: wp.array(dtype=wp.vec3),
    node_tissue: wp.array(dtype=int),
    tissue_step: wp.array(dtype=float),
    tissue_active: wp.array(dtype=int),
    constrained: wp.array(dtype=int),
    geo: ContactGeometry,
    out: wp.array2d(dtype=float),
):
    """Rows 0, 1: the penalty energy change of each node from u to u + step * d, and its size."""
    n = wp.tid()
    ts = node_tissue[n]
    out[0, n] = 0.0
    out[1, n] = 0.0
    k = geo.k_node[n]
    if tissue_active[ts] == 0 or constrained[n] != 0 or k == 0.0:
        return
    un = u[n]
    dx = tissue_step[ts] * d[n]
    g0 = geo.rest_gap[n]
    de = 0.0
    if geo.plane_on[ts] != 0:
        nrm = geo.plane_n[ts]
        de += penalty_increment(g0[0] + wp.dot(nrm, un), wp.dot(nrm, dx))
    if geo.hf_nx[ts] > 0:
        h0 = height_field(geo, ts, n, un)
        h1 = height_field(geo, ts, n, un + dx)
        # Off the grid the height field does not constrain: its gap there counts as +inf.
        ga = wp.inf
        gb = wp.inf
        if h0[0] > 0.0:
            ga = g0[1] + un[2] - h0[1]
        if h1[0] > 0.0:
            gb = g0[1] + un[2] + dx[2] - h1[1]
        if h0[0] > 0.0 and h1[0] > 0.0:
            de += penalty_increment(ga, dx[2] - (h1[1] - h0[1]))
        else:
            de += wp.min(gb, 0.0) * wp.min(gb, 0.0) - wp.min(ga, 0.0) * wp.min(ga, 0.0)
    de *= 0.5 * k
    out[0, n] = de
    out[1, n] = wp.abs(de)


@wp.kernel
def add_node_blocks(
    diag_index: wp.array(dtype=int),
    stiff: wp.array(dtype=wp.mat33),
    node_tissue: wp.array(dtype=int),
    tissue_active: wp.array(dtype=int),
    constrained: wp.array(dtype=int),
    values: wp.array(dtype=wp.mat33),
):
    """Add each free node's contact Hessian to its diagonal block of the assembled matrix."""
    n = wp.tid()
    if tissue_active[node_tissue[n]] == 0 or constrained[n] != 0:
        return
    values[diag_index[n]] = values[diag_index[n]] + stiff[n]


# --------------------------------------------------------------------------- reductions
@wp.kernel
def chunk_sums(
    values: wp.array2d(dtype=float),
    chunk_lo: wp.array(dtype=int),
    chunk_hi: wp.array(dtype=int),
    partial: wp.array2d(dtype=wp.float64),
):
    """Sum of values[row, lo:hi] per chunk, accumulated in float64 in index order."""
    row, c = wp.tid()
    acc = wp.float64(0.0)
    for i in range(chunk_lo[c], chunk_hi[c]):
        acc += wp.float64(values[row, i])
    partial[row, c] = acc


@wp.kernel
def segment_sums(
    partial: wp.array2d(dtype=wp.float64),
    seg_lo: wp.array(dtype=int),
    seg_hi: wp.array(dtype=int),
    out: wp.array2d(dtype=wp.float64),
):
    row, s = wp.tid()
    acc = wp.float64(0.0)
    for c in range(seg_lo[s], seg_hi[s]):
        acc += partial[row, c]
    out[row, s] = acc


@wp.kernel
def min_per_chunk(
    values: wp.array(dtype=float),
    chunk_lo: wp.array(dtype=int),
    chunk_hi: wp.array(dtype=int),
    partial: wp.array(dtype=float),
):
    c = wp.tid()
    m = float(1.0e30)  # noqa: UP018 (Warp: a variable mutated in a dynamic loop)
    for i in range(chunk_lo[c], chunk_hi[c]):
        m = wp.min(m, values[i])
    partial[c] = m


@wp.kernel
def min_per_segment(
    partial: wp.array(dtype=float),
    seg_lo: wp.array(dtype=int),
    seg_hi: wp.array(dtype=int),
    out: wp.array(dtype=float),
):
    s = wp.tid()
    m = float(1.0e30)  # noqa: UP018 (Warp: a variable mutated in a dynamic loop)
    for c in range(seg_lo[s], seg_hi[s]):
        m = wp.min(m, partial[c])
    out[s] = m


# --------------------------------------------------------------------------- preconditioner
@wp.kernel
def block_jacobi_inverse(
    values: wp.array(dtype=wp.mat33),
    diag_index: wp.array(dtype=int),
    inv: wp.array(dtype=wp.mat33),
):
    """Inverse of each node's 3x3 diagonal block (identity where it is singular)."""
    n = wp.tid()
    blk = values[diag_index[n]]
    det = wp.determinant(blk)
    scale = wp.abs(blk[0, 0]) + wp.abs(blk[1, 1]) + wp.abs(blk[2, 2])
    if wp.abs(det) > 1.0e-12 * scale * scale * scale and scale > 0.0:
        inv[n] = wp.inverse(blk)
    else:
        inv[n] = wp.identity(n=3, dtype=float)


@wp.kernel
def permute_blocks(
    src: wp.array(dtype=wp.mat33),
    perm: wp.array(dtype=int),
    dst: wp.array(dtype=wp.mat33),
):
    k = wp.tid()
    dst[k] = src[perm[k]]


@wp.kernel
def block_diag_mv(
    inv: wp.array(dtype=wp.mat33),
    x: wp.array(dtype=wp.vec3),
    y: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    alpha: float,
    beta: float,
):
    n = wp.tid()
    z[n] = alpha * (inv[n] * x[n]) + beta * y[n]


@wp.kernel
def masked_block_mv(
    offsets: wp.array(dtype=int),
    columns: wp.array(dtype=int),
    values: wp.array(dtype=wp.mat33),
    node_tissue: wp.array(dtype=int),
    active: wp.array(dtype=int),
    x: wp.array(dtype=wp.vec3),
    y: wp.array(dtype=wp.vec3),
    z: wp.array(dtype=wp.vec3),
    alpha: float,
    beta: float,
):
    """z = alpha A x + beta y over the block rows of active tissues; z = beta y elsewhere
    (where x is zero, so that this is still A x there). y may be z."""
    n = wp.tid()
    acc = wp.vec3()
    if active[node_tissue[n]] != 0:
        for k in range(offsets[n], offsets[n + 1]):
            acc += values[k] * x[columns[k]]
    out = alpha * acc
    if beta != 0.0:
        out = out + beta * y[n]
    z[n] = out
