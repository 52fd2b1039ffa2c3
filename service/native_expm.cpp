// The MPC's discretization in C++ (service/native.py loads it with ctypes): for each node the
// exact discretization of the affine QP-state model (paper eq. (12), service/discretize.py),
//
//     exp(h [[A, B, c], [0, 0, 0]]) = [[A_d, B_d, c_d], [0, I, 0], [0, 0, 1]],
//     c = f - A x0 - B u0,
//
// from the continuous chart model of the full state z (20) restricted to the QP state
// (x = z[keep], 17 entries). The exponential is service.discretize.expm_batch's: degree-16
// Taylor polynomial evaluated Paterson-Stockmeyer style (powers X^1..X^4, Horner in X^4),
// scaling 2^s from alpha = min(max(d2, d3), max(d3, d4)), d_p = ||X^p||_F^(1/p), until
// alpha / 2^s <= theta_16 (Al-Mohy & Higham 2009), the scaling folded into the coefficients.
// Two differences, both exact: s is chosen per node (service/discretize.py takes the stack's
// largest; a 5 ms stance node then skips the squarings a 10 ms flight node needs), and every
// matrix is held as its top 17 rows plus the scalar d of its [0, d I] bottom rows (the
// augmented rows of X are zero, so every polynomial in X has that form): a product costs
// 17 x 17 x 21 multiply-adds instead of 21^3.
//
// This file includes neither Eigen nor Pinocchio, so it can be compiled for the build
// machine's vector units (-march=native) without touching the other file's types.
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>

namespace {

constexpr int kNx = 17;              // the QP state (service.mpc.QP_STATE)
constexpr int kNu = 3;               // wheel torques
constexpr int kAug = kNu + 1;        // the augmented columns: inputs and the affine term
constexpr int kCols = kNx + kAug;    // 21
constexpr double kTheta16 = 0.8246031916386087;
constexpr int kPositions = 3;        // the position entries lead the QP state

// A polynomial in the augmented matrix: top rows [U1 | U2] (17 x 21, padded with zero columns
// to a multiple of the vector width) and bottom rows [0 | d I].
constexpr int kPad = 24;
struct Aug {
  alignas(64) double top[kNx][kPad];
  double d;
};

// A vector of doubles (GCC/Clang vector extension): eight in one AVX-512 register where the build
// machine has them (-march=native), four otherwise (one AVX or two SSE registers); the tiles of
// `multiply` take as many rows as keep their accumulators in the register file.
#if defined(__AVX512F__)
constexpr int kLanes = 8;
constexpr int kTileRows = 8;
typedef double Vec __attribute__((vector_size(64)));
#else
constexpr int kLanes = 4;
constexpr int kTileRows = 2;
typedef double Vec __attribute__((vector_size(32)));
#endif
constexpr int kVecs = kPad / kLanes;

// 1.0 on the augmented columns (kNx .. kPad - 1), 0.0 on the state's.
struct AugMask {
  double lanes[kPad];
  constexpr AugMask() : lanes() {
    for (int j = 0; j < kPad; ++j) lanes[j] = j < kNx ? 0.0 : 1.0;
  }
};

// The sum of a vector's lanes, pairwise (log2(kLanes) dependent additions).
inline double lane_sum(Vec v) {
  double t[kLanes];
  for (int l = 0; l < kLanes; ++l) t[l] = v[l];
  for (int width = kLanes / 2; width >= 1; width /= 2)
    for (int l = 0; l < width; ++l) t[l] += t[l + width];
  return t[0];
}

// Rows i0 .. i0 + R - 1 of out = a b (see multiply), in registers: each row's kPad columns
// accumulated over k in a's order, b's row k read once for the R rows.
template <int R>
inline void multiply_rows(const Aug& a, const Aug& b, Aug& out, int i0, int first, bool a_eye) {
  // the augmented columns' term d_b a2: a's row times the mask of those columns (exact: x 1 or x 0)
  static constexpr int kFirstAug = kNx / kLanes;  // the first vector holding an augmented column
  alignas(64) static constexpr AugMask kMask{};
  const Vec* mask = reinterpret_cast<const Vec*>(kMask.lanes);
  Vec acc[R][kVecs];
  for (int r = 0; r < R; ++r) {
    const Vec* ar = reinterpret_cast<const Vec*>(a.top[i0 + r]);
    for (int v = 0; v < kFirstAug; ++v) acc[r][v] = Vec{};
    for (int v = kFirstAug; v < kVecs; ++v) acc[r][v] = b.d * (ar[v] * mask[v]);
  }
  for (int k = first; k < kNx; ++k) {
    const Vec* bk = reinterpret_cast<const Vec*>(b.top[k]);
    for (int r = 0; r < R; ++r) {
      const double aik = a.top[i0 + r][k];
      for (int v = 0; v < kVecs; ++v) acc[r][v] += aik * bk[v];
    }
  }
  for (int r = 0; r < R; ++r) {
    if (a_eye && i0 + r < first) {
      const Vec* bi = reinterpret_cast<const Vec*>(b.top[i0 + r]);
      for (int v = 0; v < kVecs; ++v) acc[r][v] += bi[v];
    }
    Vec* o = reinterpret_cast<Vec*>(out.top[i0 + r]);
    for (int v = 0; v < kVecs; ++v) o[v] = acc[r][v];
  }
}

// out = a b: top = [a1 b1 | a1 b2 + d_b a2], d = d_a d_b, with the products over a's columns
// `first`..16 only. Columns 0..2 of the QP state are the positions, on which nothing depends:
// when they are zero in X, they are zero in every power of X (a product with a power of X on
// the left starts at k = 3, `a_eye` false) and [I; 0] in any polynomial with constant term I
// (`a_eye` true: row i < 3 of b is added instead). `out` may not be `a` or `b`.
// The rows past the last whole tile join it (a lone row's accumulators would wait on its own
// FMAs).
void multiply(const Aug& a, const Aug& b, Aug& out, int first, bool a_eye) {
  constexpr int kLast = kTileRows + kNx % kTileRows;
  int i = 0;
  for (; i + kLast < kNx; i += kTileRows) multiply_rows<kTileRows>(a, b, out, i, first, a_eye);
  multiply_rows<kLast>(a, b, out, i, first, a_eye);
  out.d = a.d * b.d;
}

// ||X||_F of the whole augmented matrix (the bottom block d I4 included), the squares summed in
// kLanes partial sums (one per vector lane; a single running sum would wait on each addition).
double frobenius(const Aug& a) {
  Vec sum{};
  for (int i = 0; i < kNx; ++i) {
    const Vec* row = reinterpret_cast<const Vec*>(a.top[i]);
    for (int v = 0; v < kVecs; ++v) sum += row[v] * row[v];
  }
  return std::sqrt(4.0 * a.d * a.d + lane_sum(sum));
}

// r = p + coeff[0] I + coeff[1] X + coeff[2] X^2 + coeff[3] X^3 (`p` may be `r`).
void combine(const Aug& p, const Aug& x, const Aug& x2, const Aug& x3, const double coeff[4], Aug& r) {
  for (int i = 0; i < kNx; ++i) {
    const Vec* pv = reinterpret_cast<const Vec*>(p.top[i]);
    const Vec* xv = reinterpret_cast<const Vec*>(x.top[i]);
    const Vec* x2v = reinterpret_cast<const Vec*>(x2.top[i]);
    const Vec* x3v = reinterpret_cast<const Vec*>(x3.top[i]);
    Vec* rv = reinterpret_cast<Vec*>(r.top[i]);
    for (int v = 0; v < kVecs; ++v) rv[v] = pv[v] + (coeff[1] * xv[v] + coeff[2] * x2v[v] + coeff[3] * x3v[v]);
    r.top[i][i] += coeff[0];
  }
  r.d = p.d + (coeff[0] + coeff[1] * x.d + coeff[2] * x2.d + coeff[3] * x3.d);
}

// exp(x) (the top rows; its bottom rows are [0, I]).
void expm(const Aug& x, Aug& e) {
  Aug x2, x3, x4, tmp;
  bool positions_free = true;  // X's position columns are zero (in the MPC's models: exactly)
  for (int i = 0; i < kNx; ++i)
    for (int j = 0; j < kPositions; ++j) positions_free = positions_free && x.top[i][j] == 0.0;
  const int first = positions_free ? kPositions : 0;
  multiply(x, x, x2, first, false);
  multiply(x2, x, x3, first, false);
  multiply(x2, x2, x4, first, false);
  const double d2 = std::sqrt(frobenius(x2)), d3 = std::cbrt(frobenius(x3)), d4 = std::sqrt(std::sqrt(frobenius(x4)));
  const double alpha = std::fmin(std::fmax(d2, d3), std::fmax(d3, d4));
  const int needed = alpha > 0.0 ? static_cast<int>(std::ceil(std::log2(alpha / kTheta16))) : 0;
  const int s = needed > 0 ? needed : 0;
  // c_k 2^(-s k), c_k = 1/k!
  double coeff[17];
  double factorial = 1.0;
  for (int k = 0; k <= 16; ++k) {
    if (k > 0) factorial *= k;
    coeff[k] = std::ldexp(1.0 / factorial, -s * k);
  }
  // Horner in X^4: e = B0 + X^4 (B1 + X^4 (B2 + X^4 (B3 + c16 X^4))), B_j = sum_i c_{4j+i} X^i.
  for (int i = 0; i < kNx; ++i)
    for (int j = 0; j < kPad; ++j) e.top[i][j] = coeff[16] * x4.top[i][j];
  e.d = coeff[16] * x4.d;
  combine(e, x, x2, x3, coeff + 12, e);
  for (int j = 2; j >= 0; --j) {
    multiply(x4, e, tmp, first, false);
    combine(tmp, x, x2, x3, coeff + 4 * j, e);
  }
  for (int k = 0; k < s; ++k) {
    multiply(e, e, tmp, first, positions_free);
    e = tmp;
  }
}

}  // namespace

extern "C" {

// Discretize n nodes (see the file comment). Inputs, C-contiguous: the chart model of z
// (nz = 20) A (n, nz, nz), B (n, nz, 3), f (n, nz); the linearization points z0 (n, nz) and
// u0 (n, 3); the steps dts (n) s; keep (17) the QP state's entries of z. Outputs: Ad (n, 17, 17),
// Bd (n, 17, 3), cd (n, 17). Returns 0, or -1 for a QP state of another size or a step <= 0.
int archer_discretize(int n, int nz, int nx, const int32_t* keep, const double* a_mat, const double* b_mat,
                      const double* f_vec, const double* z0, const double* u0, const double* dts, double* ad,
                      double* bd, double* cd) {
  if (nx != kNx) return -1;
  for (int i = 0; i < kNx; ++i)
    if (keep[i] < 0 || keep[i] >= nz) return -1;
  Aug x, e;
  std::memset(&x, 0, sizeof(x));  // the padding columns stay zero
  for (int k = 0; k < n; ++k) {
    const double h = dts[k];
    if (!(h > 0.0)) return -1;
    const double* a = a_mat + static_cast<std::ptrdiff_t>(k) * nz * nz;
    const double* b = b_mat + static_cast<std::ptrdiff_t>(k) * nz * kNu;
    const double* f = f_vec + static_cast<std::ptrdiff_t>(k) * nz;
    const double* z = z0 + static_cast<std::ptrdiff_t>(k) * nz;
    const double* u = u0 + static_cast<std::ptrdiff_t>(k) * kNu;
    // x.top = h [A B c] with h c = h f - [hA hB] [z; u], the dot products in vector lanes
    alignas(64) double w[kPad] = {};
    for (int j = 0; j < kNx; ++j) w[j] = z[keep[j]];
    for (int j = 0; j < kNu; ++j) w[kNx + j] = u[j];
    const Vec* wv = reinterpret_cast<const Vec*>(w);
    for (int i = 0; i < kNx; ++i) {
      const double* a_row = a + keep[i] * nz;
      const double* b_row = b + keep[i] * kNu;
      double* x_row = x.top[i];
      for (int j = 0; j < kNx; ++j) x_row[j] = h * a_row[keep[j]];
      for (int j = 0; j < kNu; ++j) x_row[kNx + j] = h * b_row[j];
      x_row[kCols - 1] = 0.0;
      const Vec* xv = reinterpret_cast<const Vec*>(x_row);
      Vec dot = xv[0] * wv[0];
      for (int v = 1; v < kVecs; ++v) dot += xv[v] * wv[v];
      x_row[kCols - 1] = h * f[keep[i]] - lane_sum(dot);
    }
    x.d = 0.0;
    expm(x, e);
    double* ad_k = ad + static_cast<std::ptrdiff_t>(k) * kNx * kNx;
    double* bd_k = bd + static_cast<std::ptrdiff_t>(k) * kNx * kNu;
    double* cd_k = cd + static_cast<std::ptrdiff_t>(k) * kNx;
    for (int i = 0; i < kNx; ++i) {
      for (int j = 0; j < kNx; ++j) ad_k[i * kNx + j] = e.top[i][j];
      for (int j = 0; j < kNu; ++j) bd_k[i * kNu + j] = e.top[i][kNx + j];
      cd_k[i] = e.top[i][kCols - 1];
    }
  }
  return 0;
}

}  // extern "C"
