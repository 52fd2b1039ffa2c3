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

namespace {

// A vector of doubles (GCC/Clang vector extension): eight in one AVX-512 register where the build
// machine has them (-march=native), four otherwise (one AVX or two SSE registers); `VecU` loads
// and stores at any double's address. A tile's kTileCols columns are kSub vectors; the tiles take
// as many rows as keep their accumulators in the register file.
#if defined(__AVX512F__)
constexpr int kLanes = 8;
constexpr int kTileRows = 8;
#else
constexpr int kLanes = 4;
constexpr int kTileRows = 4;
#endif
constexpr int kSub = 2;
constexpr int kTileCols = kSub * kLanes;  // 16 with AVX-512, 8 otherwise
constexpr int kQgVecs = 2 * kSub;         // Q G's column block: 2 kTileCols (the scratch width's multiple)
typedef double Vec __attribute__((vector_size(8 * kLanes)));
typedef double VecU __attribute__((vector_size(8 * kLanes), aligned(8)));

// Register tiles of R rows x kTileCols columns (c = c0 .. c0 + kTileCols - 1):
// out[r][c] = sum_m a[r][m] in[m][c] (the prediction, R rows of Ad times G_{k-1}; terms in m's
// order, starting from 0), and h[i0 + r][c] += sum_a g[a][i0 + r] qg[a][c] (the Hessian; terms in
// a's order).
template <int R>
inline void predict_tile(const double* a, int lda, const double* in, int nx, int nv, int c0, double* out) {
  Vec acc[R][kSub] = {};
  for (int m = 0; m < nx; ++m) {
    const VecU* x = reinterpret_cast<const VecU*>(in + static_cast<size_t>(m) * nv + c0);
    Vec xv[kSub];
    for (int v = 0; v < kSub; ++v) xv[v] = x[v];
    for (int r = 0; r < R; ++r) {
      const double arm = a[r * lda + m];
      for (int v = 0; v < kSub; ++v) acc[r][v] += arm * xv[v];
    }
  }
  for (int r = 0; r < R; ++r) {
    VecU* o = reinterpret_cast<VecU*>(out + static_cast<size_t>(r) * nv + c0);
    for (int v = 0; v < kSub; ++v) o[v] = acc[r][v];
  }
}

template <int R, int S>
inline void hessian_tile(const double* const* g, const double* const* qg, int nc, int i0, int c0, int nv, double* h) {
  Vec acc[R][S];
  for (int r = 0; r < R; ++r) {
    const VecU* hr = reinterpret_cast<const VecU*>(h + static_cast<size_t>(i0 + r) * nv + c0);
    for (int v = 0; v < S; ++v) acc[r][v] = hr[v];
  }
  for (int a = 0; a < nc; ++a) {
    const VecU* x = reinterpret_cast<const VecU*>(qg[a] + c0);
    Vec xv[S];
    for (int v = 0; v < S; ++v) xv[v] = x[v];
    const double* ga = g[a] + i0;
    for (int r = 0; r < R; ++r)
      for (int v = 0; v < S; ++v) acc[r][v] += ga[r] * xv[v];
  }
  for (int r = 0; r < R; ++r) {
    VecU* hr = reinterpret_cast<VecU*>(h + static_cast<size_t>(i0 + r) * nv + c0);
    for (int v = 0; v < S; ++v) hr[v] = acc[r][v];
  }
}

// Rows i0 .. i0 + R - 1 of predict's tile at column c0, R a run time count up to kMaxTileRows
// (a remainder of rows is one tile: a single row's accumulator would wait on its own FMAs).
constexpr int kMaxTileRows = kTileRows + kTileRows / 2;
void predict_rows(int rows, const double* a, int lda, const double* in, int nx, int nv, int c0, double* out) {
  switch (rows) {
#define ARCHER_PREDICT_CASE(R) \
  case R:                      \
    predict_tile<R>(a, lda, in, nx, nv, c0, out); \
    break;
    ARCHER_PREDICT_CASE(1) ARCHER_PREDICT_CASE(2) ARCHER_PREDICT_CASE(3) ARCHER_PREDICT_CASE(4)
    ARCHER_PREDICT_CASE(5) ARCHER_PREDICT_CASE(6)
#if defined(__AVX512F__)
    ARCHER_PREDICT_CASE(7) ARCHER_PREDICT_CASE(8) ARCHER_PREDICT_CASE(9) ARCHER_PREDICT_CASE(10)
    ARCHER_PREDICT_CASE(11) ARCHER_PREDICT_CASE(12)
#endif
#undef ARCHER_PREDICT_CASE
    default:
      break;
  }
}

// out (nx rows of width nvp, a multiple of kTileCols) = A G_{k-1} on the columns c < np (in:
// G_{k-1}, zero from column np on): tiles of kTileCols columns (the columns past np they reach get
// zeros), rows in
// tiles of kTileRows, the last up to kMaxTileRows rows in one tile.
void predict(const double* A, const double* in, int nx, int nvp, int np, double* out) {
  for (int c0 = 0; c0 < np; c0 += kTileCols) {
    int i = 0;
    for (; nx - i > kMaxTileRows; i += kTileRows)
      predict_tile<kTileRows>(A + i * nx, nx, in, nx, nvp, c0, out + static_cast<size_t>(i) * nvp);
    predict_rows(nx - i, A + i * nx, nx, in, nx, nvp, c0, out + static_cast<size_t>(i) * nvp);
  }
}

// h[:nk, :nk]'s upper triangle += G^T QG (g[a], qg[a]: row a of G_k[rows] and of QG, width nvp,
// a multiple of kTileCols, zero from column nk on; h nvp x nvp): per kTileRows rows, tiles from
// the diagonal's vector on to nk, kTileCols columns wide on their grid and one vector wide off it
// or where fewer remain (they also reach entries below the diagonal, which the caller ignores,
// and rows and columns past nk, adding zeros).
void update_hessian(const double* const* g, const double* const* qg, int nc, int nk, int nvp, double* h) {
  const int end = (nk + kLanes - 1) / kLanes * kLanes;
  for (int i0 = 0; i0 < nk; i0 += kTileRows) {
    int c0 = i0 - i0 % kLanes;
    if (c0 % kTileCols != 0 && c0 < end) {  // one vector to the wide tiles' grid (kTileCols = 2 kLanes)
      hessian_tile<kTileRows, 1>(g, qg, nc, i0, c0, nvp, h);
      c0 += kLanes;
    }
    for (; c0 + kTileCols <= end; c0 += kTileCols) hessian_tile<kTileRows, kSub>(g, qg, nc, i0, c0, nvp, h);
    for (; c0 < end; c0 += kLanes) hessian_tile<kTileRows, 1>(g, qg, nc, i0, c0, nvp, h);
  }
}

}  // namespace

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
  const int nvp = (nv + 2 * kTileCols - 1) / (2 * kTileCols) * (2 * kTileCols);  // scratch width: whole blocks
  std::vector<double> G(2 * static_cast<size_t>(nx) * nvp, 0.0);  // G_{k-1} and G_k, (nx, nvp) each
  std::vector<double> g(2 * static_cast<size_t>(nx), 0.0);
  std::vector<double> QG(static_cast<size_t>(nc) * nvp, 0.0);
  std::vector<double> Hp(static_cast<size_t>(nvp) * nvp, 0.0);  // H's upper triangle, (nvp, nvp)
  std::vector<double> qp(nvp, 0.0);                               // q, padded
  std::vector<double> e(nc);
  std::vector<const double*> grow(nc), qrow(nc);
  // Q's pattern over the horizon: per weighted row a, the columns rows[b] where some Q_k is
  // nonzero (in b's order; the steps' zeros there add exact zeros)
  std::vector<unsigned char> any_nonzero(static_cast<size_t>(nx) * nx, 0);
  for (int k = 0; k < n; ++k) {
    const double* Qk = Q + static_cast<size_t>(k) * nx * nx;
    for (int i = 0; i < nx * nx; ++i) any_nonzero[i] |= Qk[i] != 0.0;
  }
  std::vector<int> term_start(nc + 1, 0), term_col;
  for (int a = 0; a < nc; ++a) {
    for (int b = 0; b < nc; ++b)
      if (any_nonzero[rows[a] * nx + rows[b]]) term_col.push_back(rows[b]);
    term_start[a + 1] = static_cast<int>(term_col.size());
  }
  double* prev = G.data();
  double* cur = G.data() + static_cast<size_t>(nx) * nvp;
  double* gprev = g.data();
  double* gcur = g.data() + nx;
  std::memcpy(gprev, z0, sizeof(double) * nx);
  for (int k = 0; k < n; ++k) {
    const double* A = Ad + static_cast<size_t>(k) * nx * nx;
    const double* B = Bd + static_cast<size_t>(k) * nx * nu;
    const int nk = nu * (k + 1);  // nonzero columns of G_k
    const int np = nu * k;        // of G_{k-1}
    predict(A, prev, nx, nvp, np, cur);
    for (int i = 0; i < nx; ++i) {
      double gi = cd[static_cast<size_t>(k) * nx + i];
      for (int m = 0; m < nx; ++m) gi += A[i * nx + m] * gprev[m];
      for (int c = 0; c < nu; ++c) cur[static_cast<size_t>(i) * nvp + np + c] = B[i * nu + c];
      gcur[i] = gi;
    }
    // QG = Q_k[rows, rows] G_k[rows, :nk] over Q's pattern (Q is sparse: diagonal weights and
    // two small blocks), each tile of QG summed in registers; e = (g_k - r_k)[rows]
    const double* Qk = Q + static_cast<size_t>(k) * nx * nx;
    for (int a = 0; a < nc; ++a) {
      const double* q_a = Qk + rows[a] * nx;
      const int t0 = term_start[a], t1 = term_start[a + 1];
      double* qg = QG.data() + static_cast<size_t>(a) * nvp;
      for (int c0 = 0; c0 < nk; c0 += kQgVecs * kLanes) {  // kQgVecs independent sums per term
        Vec acc[kQgVecs] = {};
        for (int t = t0; t < t1; ++t) {
          const int col = term_col[t];
          const double coef = q_a[col];
          const VecU* gv = reinterpret_cast<const VecU*>(cur + static_cast<size_t>(col) * nvp + c0);
          for (int v = 0; v < kQgVecs; ++v) acc[v] += coef * gv[v];
        }
        VecU* out = reinterpret_cast<VecU*>(qg + c0);
        for (int v = 0; v < kQgVecs; ++v) out[v] = acc[v];
      }
      e[a] = gcur[rows[a]] - r[static_cast<size_t>(k) * nx + rows[a]];
    }
    // H[:nk, :nk] upper triangle += G_k[rows]^T QG; q[:nk] += QG^T e
    for (int a = 0; a < nc; ++a) {
      grow[a] = cur + static_cast<size_t>(rows[a]) * nvp;
      qrow[a] = QG.data() + static_cast<size_t>(a) * nvp;
    }
    update_hessian(grow.data(), qrow.data(), nc, nk, nvp, Hp.data());
    for (int c0 = 0; c0 < nk; c0 += kLanes) {  // in registers, terms in a's order
      VecU* qv = reinterpret_cast<VecU*>(qp.data() + c0);
      Vec acc = *qv;
      for (int a = 0; a < nc; ++a) acc += *reinterpret_cast<const VecU*>(qrow[a] + c0) * e[a];
      *qv = acc;
    }
    for (int rr = 0; rr < nw; ++rr) {
      std::memcpy(wheel_G + (static_cast<size_t>(k) * nw + rr) * nv, cur + static_cast<size_t>(w0 + rr) * nvp,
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
    const double* hp = Hp.data() + static_cast<size_t>(i) * nvp;
    H[static_cast<size_t>(i) * nv + i] = 2.0 * (hp[i] + rdiag[i % nu]);
    for (int j = i + 1; j < nv; ++j) {
      const double v = 2.0 * hp[j];
      H[static_cast<size_t>(i) * nv + j] = v;
      H[static_cast<size_t>(j) * nv + i] = v;
    }
    q[i] = 2.0 * qp[i];
  }
  return 0;
}

}  // extern "C"
