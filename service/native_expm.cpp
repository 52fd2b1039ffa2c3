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
// 17 x 17 x 21 multiply-adds instead of 21^3. Each Horner step is one product with its block
// added in the product's accumulators, the identity last (after the small terms are summed).
//
// This file includes neither Eigen nor Pinocchio, so it can be compiled for the build
// machine's vector units (-march=native) without touching the other file's types.
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstring>
#include <utility>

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

// The sum of a vector's lanes, pairwise in registers: lane l + lane l + kLanes/2, and so on
// (log2(kLanes) dependent additions).
inline double lane_sum(const Vec& v) {
#if defined(__AVX512F__)
  const auto v4 = __builtin_shufflevector(v, v, 0, 1, 2, 3) + __builtin_shufflevector(v, v, 4, 5, 6, 7);
#else
  const Vec v4 = v;
#endif
  const auto v2 = __builtin_shufflevector(v4, v4, 0, 1) + __builtin_shufflevector(v4, v4, 2, 3);
  return v2[0] + v2[1];
}

// The identity's top rows (1.0 at (i, i)), to add c I as a vector op.
struct Eye {
  double top[kNx][kPad];
  constexpr Eye() : top() {
    for (int i = 0; i < kNx; ++i) top[i][i] = 1.0;
  }
};

// A Horner block c0 I + c1 X + c2 X^2 + c3 X^3 (coeff = c0 .. c3), added to a product.
struct Block {
  const Aug& x;
  const Aug& x2;
  const Aug& x3;
  const double* coeff;
};

// Rows i0 .. i0 + R - 1 of out = a b (+ the block `add`, see multiply), in registers: each row's
// kPad columns accumulated over k in a's order, b's row k read once for the R rows.
template <int R>
inline void multiply_rows(const Aug& a, const Aug& b, Aug& out, int i0, int first, bool a_eye, const Block* add) {
  // the augmented columns' term d_b a2: a's row times the mask of those columns (exact: x 1 or x 0)
  static constexpr int kFirstAug = kNx / kLanes;  // the first vector holding an augmented column
  alignas(64) static constexpr AugMask kMask{};
  alignas(64) static constexpr Eye kEye{};
  const Vec* mask = reinterpret_cast<const Vec*>(kMask.lanes);
  Vec acc[R][kVecs];
  for (int r = 0; r < R; ++r) {
    const int i = i0 + r;
    const Vec* ar = reinterpret_cast<const Vec*>(a.top[i]);
    if (add != nullptr) {
      const double* c = add->coeff;
      const Vec* xv = reinterpret_cast<const Vec*>(add->x.top[i]);
      const Vec* x2v = reinterpret_cast<const Vec*>(add->x2.top[i]);
      const Vec* x3v = reinterpret_cast<const Vec*>(add->x3.top[i]);
      for (int v = 0; v < kVecs; ++v) acc[r][v] = c[1] * xv[v] + c[2] * x2v[v] + c[3] * x3v[v];
      for (int v = kFirstAug; v < kVecs; ++v) acc[r][v] += b.d * (ar[v] * mask[v]);
    } else {
      for (int v = 0; v < kFirstAug; ++v) acc[r][v] = Vec{};
      for (int v = kFirstAug; v < kVecs; ++v) acc[r][v] = b.d * (ar[v] * mask[v]);
    }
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
    if (add != nullptr) {  // the block's c0 I last: the small terms are summed before meeting it
      const Vec* eye = reinterpret_cast<const Vec*>(kEye.top[i0 + r]);
      for (int v = 0; v < kVecs; ++v) acc[r][v] += add->coeff[0] * eye[v];
    }
    Vec* o = reinterpret_cast<Vec*>(out.top[i0 + r]);
    for (int v = 0; v < kVecs; ++v) o[v] = acc[r][v];
  }
}

// out = a b: top = [a1 b1 | a1 b2 + d_b a2], d = d_a d_b, with the products over a's columns
// `first`..16 only. Columns 0..2 of the QP state are the positions, on which nothing depends:
// when they are zero in X, they are zero in every power of X (a product with a power of X on
// the left starts at k = 3, `a_eye` false) and [I; 0] in any polynomial with constant term I
// (`a_eye` true: row i < 3 of b is added instead). With `add`, out = a b + that Horner block.
// `out` may not be `a`, `b` or the block's matrices. The rows past the last whole tile join it (a
// lone row's accumulators would wait on its own FMAs).
void multiply(const Aug& a, const Aug& b, Aug& out, int first, bool a_eye, const Block* add = nullptr) {
  constexpr int kLast = kTileRows + kNx % kTileRows;
  int i = 0;
  for (; i + kLast < kNx; i += kTileRows) multiply_rows<kTileRows>(a, b, out, i, first, a_eye, add);
  multiply_rows<kLast>(a, b, out, i, first, a_eye, add);
  out.d = a.d * b.d;
  if (add != nullptr) {
    const double* c = add->coeff;
    out.d += c[0] + c[1] * add->x.d + c[2] * add->x2.d + c[3] * add->x3.d;
  }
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
  // c_k 2^(-s k), c_k = 1/k! (powers of two: the products are exact)
  double coeff[17];
  const double scale = std::ldexp(1.0, -s);
  double factorial = 1.0, power = 1.0;
  for (int k = 0; k <= 16; ++k) {
    if (k > 0) {
      factorial *= k;
      power *= scale;
    }
    coeff[k] = (1.0 / factorial) * power;
  }
  // Horner in X^4: e = B0 + X^4 (B1 + X^4 (B2 + X^4 (B3 + c16 X^4))), B_j = sum_i c_{4j+i} X^i,
  // each step one product with its block added (multiply's `add`); the squarings alternate
  // between two buffers.
  Aug* cur = &e;
  Aug* next = &tmp;
  const double* c = coeff + 12;
  for (int i = 0; i < kNx; ++i)
    for (int j = 0; j < kPad; ++j)
      cur->top[i][j] = coeff[16] * x4.top[i][j] + (c[1] * x.top[i][j] + c[2] * x2.top[i][j] + c[3] * x3.top[i][j]);
  for (int i = 0; i < kNx; ++i) cur->top[i][i] += c[0];
  cur->d = coeff[16] * x4.d + (c[0] + c[1] * x.d + c[2] * x2.d + c[3] * x3.d);
  for (int j = 2; j >= 0; --j) {
    const Block block{x, x2, x3, coeff + 4 * j};
    multiply(x4, *cur, *next, first, false, &block);
    std::swap(cur, next);
  }
  for (int k = 0; k < s; ++k) {
    multiply(*cur, *cur, *next, first, positions_free);
    std::swap(cur, next);
  }
  if (cur != &e) e = *cur;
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
    // x.top = h [A B c] with h c = h f - [hA hB] [z; u], the dot products in four partial sums
    double w[kNx + kNu];
    for (int j = 0; j < kNx; ++j) w[j] = z[keep[j]];
    for (int j = 0; j < kNu; ++j) w[kNx + j] = u[j];
    for (int i = 0; i < kNx; ++i) {
      const double* a_row = a + keep[i] * nz;
      const double* b_row = b + keep[i] * kNu;
      double* x_row = x.top[i];
      double part[4] = {0.0, 0.0, 0.0, 0.0};
      for (int j = 0; j < kNx; ++j) {
        const double v = h * a_row[keep[j]];
        x_row[j] = v;
        part[j % 4] += v * w[j];
      }
      for (int j = 0; j < kNu; ++j) {
        const double v = h * b_row[j];
        x_row[kNx + j] = v;
        part[(kNx + j) % 4] += v * w[kNx + j];
      }
      x_row[kCols - 1] = h * f[keep[i]] - ((part[0] + part[2]) + (part[1] + part[3]));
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
