"""The algebraic baseline of Yang et al. (2012): Alvarez, Gomez and Sendra (2009).

The energy ``E(tk) = sum over lines of det(covariance of the corrected points)`` is a quartic in the
coefficients; its critical points are found algebraically (a cubic for one coefficient, the
resultant of two cubics as a polynomial eigenvalue problem for two).  See :mod:`.estimators`.
"""

from __future__ import annotations

import numpy as np

from ..errors import InputError
from .model import _even_poly, _monotonic_limit


def _model_ok(kappa: np.ndarray, rho_max: float) -> bool:
    """The correction is one-to-one (r C(r) increasing) and positive on [0, rho_max]."""
    k = np.concatenate([[1.0], kappa])
    return _monotonic_limit(k, np.inf) > rho_max and bool(np.all(_even_poly(k, np.linspace(0, rho_max, 64) ** 2) > 0))


def _energy_poly(xs: list[np.ndarray], n_terms: int) -> np.ndarray:
    """Coefficients of E(kappa) = sum_lines det(cov(corrected points)), a quartic.

    One coefficient: a (5,) array, low order first.  Two: a (5, 5) array ``E[i, j]`` of
    ``kappa2^i kappa4^j``.
    """
    shape = (5,) if n_terms == 1 else (5, 5)
    E = np.zeros(shape)
    for x in xs:
        r2 = np.sum(x * x, axis=1)
        # corrected point = x + sum_j kappa_j r^(2j) x : columns 0 (constant), 1.. (per kappa_j)
        terms = [x] + [x * (r2**j)[:, None] for j in range(1, n_terms + 1)]
        terms = [t - t.mean(axis=0) for t in terms]

        sxx, syy, sxy = (_moment(terms, n_terms, a, b) for a, b in ((0, 0), (1, 1), (0, 1)))
        if n_terms == 1:
            E += np.convolve(sxx, syy) - np.convolve(sxy, sxy)
        else:
            E += _polymul2(sxx, syy) - _polymul2(sxy, sxy)
    return E


def _moment(terms: list[np.ndarray], n_terms: int, a: int, b: int) -> np.ndarray:
    """Mean over points of (sum_i kappa_i T_i[:, a]) (sum_j kappa_j T_j[:, b]), kappa_0 = 1, as a polynomial."""
    if n_terms == 1:
        out = np.zeros(3)
        for i in range(2):
            for j in range(2):
                out[i + j] += np.mean(terms[i][:, a] * terms[j][:, b])
        return out
    out = np.zeros((3, 3))
    expo = [(0, 0), (1, 0), (0, 1)]
    for i in range(3):
        for j in range(3):
            out[expo[i][0] + expo[j][0], expo[i][1] + expo[j][1]] += np.mean(terms[i][:, a] * terms[j][:, b])
    return out


def _polymul2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Product of two bivariate polynomials given as coefficient arrays ``a[i, j] x^i y^j``."""
    out = np.zeros((a.shape[0] + b.shape[0] - 1, a.shape[1] + b.shape[1] - 1))
    for i in range(a.shape[0]):
        for j in range(a.shape[1]):
            if a[i, j] != 0:
                out[i:i + b.shape[0], j:j + b.shape[1]] += a[i, j] * b
    return out


def _eval2(E: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.polynomial.polynomial.polyval2d(a, b, E)


def _fit_algebraic(xs: list[np.ndarray], n_terms: int, rho_max: float):
    P = np.polynomial.polynomial
    E = _energy_poly(xs, n_terms)
    if n_terms == 1:
        roots = np.roots(P.polyder(E)[::-1])
        cands = [np.array([z.real]) for z in roots if abs(z.imag) <= 1e-8 * max(1.0, abs(z))]
        energies = [float(P.polyval(c[0], E)) for c in cands]
        n_crit = len(cands)
    else:
        cands, n_crit = _critical_points_2d(E)
        energies = [float(_eval2(E, c[0], c[1])) for c in cands]
    best, best_e = None, np.inf
    for c, e in zip(cands, energies):
        if e < best_e and _model_ok(c, rho_max):
            best, best_e = c, e
    if best is None:
        raise InputError(
            "algebraic method: no critical point of the energy gives a one-to-one correction on the image; "
            "the lines do not constrain the distortion"
        )
    info = {"critical_points": int(n_crit), "energy": float(best_e), "polynomial_degree": 4}
    return best, info


def _critical_points_2d(E: np.ndarray) -> tuple[list[np.ndarray], int]:
    """Real solutions of grad E = 0 for a bivariate quartic ``E[i, j] a^i b^j``.

    The two cubic gradient equations are written as polynomials in ``b`` with coefficients in
    ``a``; their resultant vanishes where they share a root, i.e. where the 6x6 Sylvester matrix
    ``S(a) = S0 + a S1 + a^2 S2 + a^3 S3`` is singular: a polynomial eigenvalue problem, solved by
    linearisation (an 18 x 18 generalised eigenproblem).  For every real eigenvalue ``a`` the
    common root ``b`` follows from the cubics; two Newton steps polish each solution.
    """
    from scipy.linalg import eig

    Ea = np.zeros((5, 5))
    Eb = np.zeros((5, 5))
    for i in range(5):
        for j in range(5):
            if i > 0:
                Ea[i - 1, j] += i * E[i, j]
            if j > 0:
                Eb[i, j - 1] += j * E[i, j]
    Ea, Eb = Ea[:4, :4], Eb[:4, :4]
    # coefficient of b^j in each equation, as a polynomial in a (cubic): C[eq][j] = Ea[:, j]
    n = 3  # degree in b of each equation
    S = np.zeros((4, 2 * n, 2 * n))  # S[d] multiplies a^d
    for row in range(n):  # rows of the first equation, shifted
        for j in range(n + 1):
            S[:, row, row + (n - j)] = Ea[:, j]
    for row in range(n):
        for j in range(n + 1):
            S[:, n + row, row + (n - j)] = Eb[:, j]
    m = 2 * n
    # companion linearisation of S0 + a S1 + a^2 S2 + a^3 S3
    A = np.zeros((3 * m, 3 * m))
    B = np.eye(3 * m)
    A[:m, m:2 * m] = np.eye(m)
    A[m:2 * m, 2 * m:] = np.eye(m)
    A[2 * m:, :m] = -S[0]
    A[2 * m:, m:2 * m] = -S[1]
    A[2 * m:, 2 * m:] = -S[2]
    B[2 * m:, 2 * m:] = S[3]
    w = eig(A, B, right=False)
    PP = np.polynomial.polynomial
    sols = []
    for z in w:
        if not np.isfinite(z) or abs(z.imag) > 1e-6 * max(1.0, abs(z)):
            continue
        a = float(z.real)
        pa = [float(PP.polyval(a, Ea[:, j])) for j in range(4)]
        pb = [float(PP.polyval(a, Eb[:, j])) for j in range(4)]
        rb = np.concatenate([np.roots(pa[::-1]) if np.any(pa) else [], np.roots(pb[::-1]) if np.any(pb) else []])
        for zb in rb:
            if abs(zb.imag) > 1e-6 * max(1.0, abs(zb)):
                continue
            x = np.array([a, float(zb.real)])
            for _ in range(3):  # Newton on grad E = 0
                g = np.array([_eval2(Ea, *x), _eval2(Eb, *x)])
                H = np.array([
                    [_eval2(_pd(Ea, 0), *x), _eval2(_pd(Ea, 1), *x)],
                    [_eval2(_pd(Eb, 0), *x), _eval2(_pd(Eb, 1), *x)],
                ])
                try:
                    x = x - np.linalg.solve(H, g)
                except np.linalg.LinAlgError:
                    break
            g = np.array([_eval2(Ea, *x), _eval2(Eb, *x)])
            scale = np.abs(E).max() * (1 + np.abs(x).max()) ** 3
            if np.all(np.isfinite(x)) and np.abs(g).max() <= 1e-6 * scale:
                sols.append(x)
    uniq: list[np.ndarray] = []
    for x in sols:
        if not any(np.allclose(x, y, rtol=1e-7, atol=1e-10) for y in uniq):
            uniq.append(x)
    return uniq, len(uniq)


def _pd(C: np.ndarray, axis: int) -> np.ndarray:
    """Partial derivative of a 2-D coefficient array (a^i b^j) along ``axis`` (0: a, 1: b)."""
    out = np.zeros_like(C)
    if axis == 0:
        for i in range(1, C.shape[0]):
            out[i - 1] = i * C[i]
    else:
        for j in range(1, C.shape[1]):
            out[:, j - 1] = j * C[:, j]
    return out
