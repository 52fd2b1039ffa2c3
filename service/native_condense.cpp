// The MPC's condensed QP assembly in C++ (service/native_qp.py loads it with ctypes): the
// products of service.qp.QpBuilder's "condensed" formulation (paper eq. (14)),
//
//     z_{k+1} = Ad_k z_k + Bd_k u_k + cd_k,  z_0 given  =>  z_{k+1} = G_k u + g_k,
//     G_k = Ad_k G_{k-1} + [0 .. Bd_k .. 0],  g_k = Ad_k g_{k-1} + cd_k  (G_{-1} = 0, g_{-1} = z_0),
//     H = 2 (sum_k G_k^T Q_k G_k + diag(R repeated)),  q = 2 sum_k G_k^T Q_k (g_k - r_k),
//
// with u = (u_0 .. u_{N-1}) (nu N entries). G_k is block lower triangular (u_j acts from z_{j+1}
// on), so step k touches only its first nu (k + 1) columns; the weights' products run over the
// weighted rows of z only (`rows`, the support of the cost's mask, as the Python builder). Also
// the wheel-rate rows of G and g (the bounded rows of the QP's constraint matrix).
//
// Plain loops, no Eigen, no BLAS, so this file is compiled for the build machine's vector units
// (-march=native) like native_expm.cpp.
#include <cstdint>
#include <cstring>
#include <vector>

extern "C" {

// Shapes (row-major): z0 (nx), Ad (n, nx, nx), Bd (n, nx, nu), cd (n, nx), Q (n, nx, nx),
// r (n, nx), rdiag (nu), rows (nc) int32 in 0..nx-1. Outputs: H (nv, nv) full (symmetric for a
// symmetric Q), q (nv), wheel_G (n, nw, nv) = G_k[w0 .. w0+nw-1, :], wheel_g (n, nw). Returns 0,
// or -1 for sizes out of range (nothing written).
int archer_condense(int n, int nx, int nu, int nc, const int32_t* rows, int w0, int nw, const double* z0,
                    const double* Ad, const double* Bd, const double* cd, const double* Q, const double* r,
                    const double* rdiag, double* H, double* q, double* wheel_G, double* wheel_g) {
  if (n < 1 || nx < 1 || nu < 1 || nc < 0 || nc > nx || nw < 0 || w0 < 0 || w0 + nw > nx) return -1;
  for (int a = 0; a < nc; ++a) {
    if (rows[a] < 0 || rows[a] >= nx) return -1;
  }
  const int nv = nu * n;
  std::vector<double> G(2 * static_cast<size_t>(nx) * nv, 0.0);  // G_{k-1} and G_k, (nx, nv) each
  std::vector<double> g(2 * static_cast<size_t>(nx), 0.0);
  std::vector<double> QG(static_cast<size_t>(nc) * nv);
  std::vector<double> e(nc);
  double* prev = G.data();
  double* cur = G.data() + static_cast<size_t>(nx) * nv;
  double* gprev = g.data();
  double* gcur = g.data() + nx;
  std::memcpy(gprev, z0, sizeof(double) * nx);
  std::memset(H, 0, sizeof(double) * nv * nv);
  std::memset(q, 0, sizeof(double) * nv);
  for (int k = 0; k < n; ++k) {
    const double* A = Ad + static_cast<size_t>(k) * nx * nx;
    const double* B = Bd + static_cast<size_t>(k) * nx * nu;
    const int nk = nu * (k + 1);  // nonzero columns of G_k
    const int np = nu * k;        // of G_{k-1}
    for (int i = 0; i < nx; ++i) {
      double* __restrict__ out = cur + static_cast<size_t>(i) * nv;
      for (int c = 0; c < np; ++c) out[c] = 0.0;
      double gi = cd[static_cast<size_t>(k) * nx + i];
      for (int m = 0; m < nx; ++m) {
        const double aim = A[i * nx + m];
        if (aim == 0.0) continue;  // structural zeros (the positions' columns): the same sum
        const double* __restrict__ in = prev + static_cast<size_t>(m) * nv;
        for (int c = 0; c < np; ++c) out[c] += aim * in[c];
        gi += aim * gprev[m];
      }
      for (int c = 0; c < nu; ++c) out[np + c] = B[i * nu + c];
      gcur[i] = gi;
    }
    // QG = Q_k[rows, rows] G_k[rows, :nk]; e = (g_k - r_k)[rows]
    const double* Qk = Q + static_cast<size_t>(k) * nx * nx;
    for (int a = 0; a < nc; ++a) {
      double* __restrict__ qg = QG.data() + static_cast<size_t>(a) * nv;
      for (int c = 0; c < nk; ++c) qg[c] = 0.0;
      for (int b = 0; b < nc; ++b) {
        const double qab = Qk[rows[a] * nx + rows[b]];
        if (qab == 0.0) continue;  // Q is sparse (diagonal weights and two small blocks)
        const double* __restrict__ gb = cur + static_cast<size_t>(rows[b]) * nv;
        for (int c = 0; c < nk; ++c) qg[c] += qab * gb[c];
      }
      e[a] = gcur[rows[a]] - r[static_cast<size_t>(k) * nx + rows[a]];
    }
    // H[:nk, :nk] upper triangle += G_k[rows]^T QG; q[:nk] += QG^T e
    for (int a = 0; a < nc; ++a) {
      const double* __restrict__ ga = cur + static_cast<size_t>(rows[a]) * nv;
      const double* __restrict__ qg = QG.data() + static_cast<size_t>(a) * nv;
      for (int i = 0; i < nk; ++i) {
        const double gai = ga[i];
        if (gai == 0.0) continue;
        double* __restrict__ h = H + static_cast<size_t>(i) * nv;
        for (int j = i; j < nk; ++j) h[j] += gai * qg[j];
      }
      for (int c = 0; c < nk; ++c) q[c] += qg[c] * e[a];
    }
    for (int rr = 0; rr < nw; ++rr) {
      std::memcpy(wheel_G + (static_cast<size_t>(k) * nw + rr) * nv, cur + static_cast<size_t>(w0 + rr) * nv,
                  sizeof(double) * nv);
      wheel_g[static_cast<size_t>(k) * nw + rr] = gcur[w0 + rr];
    }
    double* t = prev;
    prev = cur;
    cur = t;
    t = gprev;
    gprev = gcur;
    gcur = t;
  }
  for (int i = 0; i < nv; ++i) {
    H[static_cast<size_t>(i) * nv + i] += rdiag[i % nu];
    for (int j = i; j < nv; ++j) {
      const double v = 2.0 * H[static_cast<size_t>(i) * nv + j];
      H[static_cast<size_t>(i) * nv + j] = v;
      H[static_cast<size_t>(j) * nv + i] = v;
    }
    q[i] *= 2.0;
  }
  return 0;
}

}  // extern "C"
