// One SQP pass's QP in one call (service/native_pass.py loads it with ctypes): what
// service.mpc.Mpc.affine_model, Mpc._cost and service.qp.QpBuilder.build do between a native
// rollout's chart model and OSQP, for the condensed formulation and one chart per step change
// that is the identity (chart "single", or a constant reference orientation):
//
// 1. the exact discretization of every node over the QP state (archer_discretize,
//    native_expm.cpp): x_{k+1} = Ad_k x_k + Bd_k u_k + cd_k;
// 2. the impact maps folded in (Mpc._compose_impacts_and_charts): at an impact step k only the
//    velocity rows change, x+ = x_pre + J (x - x_pre) with J's velocity rows jv = rows[:, keep]:
//    Ad_k[vel] = jv Ad_k, Bd_k[vel] = jv Bd_k, cd_k[vel] = jv (cd_k - x_pre) + v_plus;
// 3. the stage cost's velocity block about the rollout (service.mpc_cost.StageCost.about):
//    Q_k[lv, lv] = R_k^T W_v R_k, r_k[lv] = R_k^T v_ref_k (knots 1..N, R_k = R(q_k));
// 4. the condensed products (archer_condense, native_condense.cpp);
// 5. OSQP's arrays in the builder's CSC order: P data = H[p_src] (upper triangle), A data =
//    [1, wheel rows of G][a_src], the bounds l = [-u_max, wheel_lo - g_wheel],
//    u = [u_max, wheel_hi - g_wheel].
//
// The Python path stays the reference (tests/test_native_pass.py holds the two equal).
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

extern "C" int archer_discretize(int n, int nz, int nx, const int32_t* keep, const double* a_mat, const double* b_mat,
                                 const double* f_vec, const double* z0, const double* u0, const double* dts, double* ad,
                                 double* bd, double* cd);
extern "C" int archer_condense(int n, int nx, int nu, int nc, const int32_t* rows, int w0, int nw, const double* z0,
                               const double* Ad, const double* Bd, const double* cd, const double* Q, const double* r,
                               const double* rdiag, double* H, double* q, double* wheel_G, double* wheel_g);

struct ArcherOsqp;  // native_osqp.cpp
extern "C" int archer_osqp_solve(ArcherOsqp* session, const double* p_data, const double* q, const double* a_data,
                                 const double* l, const double* u, const double* x0, double* xy_out, double* info);

extern "C" {

// The arguments of one pass (service/native_pass.py mirrors this layout). Shapes row-major;
// nvm = nz / 2 the model's velocity size, the chart state z = [config (nz - nvm), velocity (nvm)].
struct ArcherQpPass {
  int n, nz, nx, nu, nc, w0, nw, n_impacts, lin_vel;
  int64_t p_nnz, a_nnz;
  const int32_t* keep;          // (nx) the QP state's entries of z, the velocity ones last
  const int32_t* cost_rows;     // (nc)
  const double* a_mat;          // (n, nz, nz) chart model
  const double* b_mat;          // (n, nz, nu)
  const double* f_vec;          // (n, nz)
  const double* z;              // (n + 1, nz) the knots' chart states
  const double* rot;            // (n + 1, 3, 3) R(q_k)
  const double* inputs;         // (n, nu) N m
  const double* dts;            // (n) s
  const int32_t* impact_steps;  // (n_impacts)
  const double* impact_rows;    // (n, nvm, nz) rows of the impact steps
  const double* impact_v_plus;  // (n, nvm)
  const double* impact_z;       // (n, nz - nvm)
  const double* pre_v;          // (n, nvm) pre-impact velocities, Pinocchio order
  const int32_t* perm;          // (nvm) z[velocity] = v[perm]
  const double* cost_q;         // (n, nx, nx) the static stage weights
  const double* cost_ref;       // (n, nx)
  const double* vel_ref;        // (n + 1, 3) world m/s
  const double* w_vel;          // (3, 3)
  const double* rdiag;          // (nu)
  const double* u_max;          // (nu) N m
  const double* wheel_lo;       // (n, nw) rad/s
  const double* wheel_hi;       // (n, nw)
  const int64_t* p_src;         // (p_nnz) into H (nv, nv)
  const int64_t* a_src;         // (a_nnz) into [1, wheel_G (n, nw, nv)]
  double* ad;                   // outputs: (n, nx, nx)
  double* bd;                   // (n, nx, nu)
  double* cd;                   // (n, nx)
  double* q_stage;              // (n, nx, nx) the stage weights used
  double* r_stage;              // (n, nx)
  double* h_full;               // (nv, nv)
  double* wheel_g_mat;          // (n, nw, nv)
  double* wheel_g_vec;          // (n, nw)
  double* p_data;               // (p_nnz)
  double* q_vec;                // (nv)
  double* a_data;               // (a_nnz)
  double* l_vec;                // (nv + n nw)
  double* u_vec;                // (nv + n nw)
  double* seconds;              // (2) wall time of steps 1-2 and 3-5
};

// Returns 0, -1 for sizes the kernels refuse (a step <= 0 s, a QP state of another size), -2 for
// an index out of range.
int archer_qp_pass(const ArcherQpPass* p) {
  using clock = std::chrono::steady_clock;
  const auto t0 = clock::now();
  const int n = p->n, nz = p->nz, nx = p->nx, nu = p->nu, nw = p->nw;
  const int nvm = nz / 2, nzc = nz - nvm;
  const int nv = nu * n;
  if (p->lin_vel < 0 || p->lin_vel + 3 > nx || nx - nvm < 0) return -1;
  for (int i = 0; i < nx; ++i)
    if (p->keep[i] < 0 || p->keep[i] >= nz) return -2;
  int status = archer_discretize(n, nz, nx, p->keep, p->a_mat, p->b_mat, p->f_vec, p->z, p->inputs, p->dts, p->ad,
                                 p->bd, p->cd);
  if (status != 0) return status;
  // impacts: the velocity rows, the last nvm entries of x
  const int vel0 = nx - nvm;
  std::vector<double> jv(static_cast<size_t>(nvm) * nx), x_pre(nx), rows_a(static_cast<size_t>(nvm) * nx),
      rows_b(static_cast<size_t>(nvm) * nu), rows_c(nvm);
  for (int m = 0; m < p->n_impacts; ++m) {
    const int k = p->impact_steps[m];
    if (k < 0 || k >= n) return -2;
    const double* rows = p->impact_rows + static_cast<size_t>(k) * nvm * nz;
    for (int i = 0; i < nvm; ++i)
      for (int j = 0; j < nx; ++j) jv[static_cast<size_t>(i) * nx + j] = rows[static_cast<size_t>(i) * nz + p->keep[j]];
    for (int j = 0; j < nx; ++j) {
      const int e = p->keep[j];
      x_pre[j] = e < nzc ? p->impact_z[static_cast<size_t>(k) * nzc + e]
                         : p->pre_v[static_cast<size_t>(k) * nvm + p->perm[e - nzc]];
    }
    double* A = p->ad + static_cast<size_t>(k) * nx * nx;
    double* B = p->bd + static_cast<size_t>(k) * nx * nu;
    double* c = p->cd + static_cast<size_t>(k) * nx;
    for (int i = 0; i < nvm; ++i) {
      const double* row = jv.data() + static_cast<size_t>(i) * nx;
      double cc = 0.0;
      for (int col = 0; col < nx; ++col) {
        double s = 0.0;
        for (int j = 0; j < nx; ++j) s += row[j] * A[j * nx + col];
        rows_a[static_cast<size_t>(i) * nx + col] = s;
      }
      for (int col = 0; col < nu; ++col) {
        double s = 0.0;
        for (int j = 0; j < nx; ++j) s += row[j] * B[j * nu + col];
        rows_b[static_cast<size_t>(i) * nu + col] = s;
      }
      for (int j = 0; j < nx; ++j) cc += row[j] * (c[j] - x_pre[j]);
      rows_c[i] = cc + p->impact_v_plus[static_cast<size_t>(k) * nvm + i];
    }
    std::memcpy(A + static_cast<size_t>(vel0) * nx, rows_a.data(), sizeof(double) * nvm * nx);
    std::memcpy(B + static_cast<size_t>(vel0) * nu, rows_b.data(), sizeof(double) * nvm * nu);
    std::memcpy(c + vel0, rows_c.data(), sizeof(double) * nvm);
  }
  const auto t1 = clock::now();
  // the stage cost about the rollout: knots 1..N
  std::memcpy(p->q_stage, p->cost_q, sizeof(double) * n * nx * nx);
  std::memcpy(p->r_stage, p->cost_ref, sizeof(double) * n * nx);
  const int lv = p->lin_vel;
  for (int k = 0; k < n; ++k) {
    const double* R = p->rot + static_cast<size_t>(k + 1) * 9;
    const double* v = p->vel_ref + static_cast<size_t>(k + 1) * 3;
    double rtw[3][3];  // R^T W
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) {
        double s = 0.0;
        for (int m = 0; m < 3; ++m) s += R[m * 3 + i] * p->w_vel[m * 3 + j];
        rtw[i][j] = s;
      }
    double* Q = p->q_stage + static_cast<size_t>(k) * nx * nx;
    double* r = p->r_stage + static_cast<size_t>(k) * nx;
    for (int i = 0; i < 3; ++i) {
      for (int j = 0; j < 3; ++j) {
        double s = 0.0;
        for (int m = 0; m < 3; ++m) s += rtw[i][m] * R[m * 3 + j];
        Q[(lv + i) * nx + lv + j] = s;
      }
      double s = 0.0;
      for (int m = 0; m < 3; ++m) s += R[m * 3 + i] * v[m];
      r[lv + i] = s;
    }
  }
  std::vector<double> x0(nx);
  for (int i = 0; i < nx; ++i) x0[i] = p->z[p->keep[i]];
  status = archer_condense(n, nx, nu, p->nc, p->cost_rows, p->w0, nw, x0.data(), p->ad, p->bd, p->cd, p->q_stage,
                           p->r_stage, p->rdiag, p->h_full, p->q_vec, nw ? p->wheel_g_mat : nullptr,
                           nw ? p->wheel_g_vec : nullptr);
  if (status != 0) return status;
  const int64_t h_size = static_cast<int64_t>(nv) * nv, g_size = static_cast<int64_t>(n) * nw * nv;
  for (int64_t i = 0; i < p->p_nnz; ++i) {
    const int64_t s = p->p_src[i];
    if (s < 0 || s >= h_size) return -2;
    p->p_data[i] = p->h_full[s];
  }
  for (int64_t i = 0; i < p->a_nnz; ++i) {
    const int64_t s = p->a_src[i];
    if (s < 0 || s > g_size) return -2;
    p->a_data[i] = s == 0 ? 1.0 : p->wheel_g_mat[s - 1];
  }
  for (int i = 0; i < nv; ++i) {
    p->l_vec[i] = -p->u_max[i % nu];
    p->u_vec[i] = p->u_max[i % nu];
  }
  for (int i = 0; i < n * nw; ++i) {
    p->l_vec[nv + i] = p->wheel_lo[i] - p->wheel_g_vec[i];
    p->u_vec[nv + i] = p->wheel_hi[i] - p->wheel_g_vec[i];
  }
  const auto t2 = clock::now();
  p->seconds[0] = std::chrono::duration<double>(t1 - t0).count();
  p->seconds[1] = std::chrono::duration<double>(t2 - t1).count();
  return 0;
}

// The pass and its QP's screened solve (archer_osqp_solve, native_osqp.cpp, on a session of
// the builder's pattern) in one call, the inputs as the primal warm start (the condensed
// formulation's variables are the inputs). 0, the pass's refusal (< 0), -3 for a session
// without a pattern, or 100 + OSQP's setup error.
int archer_qp_pass_solve(const ArcherQpPass* p, ArcherOsqp* session, double* xy_out, double* info) {
  const int status = archer_qp_pass(p);
  if (status != 0) return status;
  const int solved = archer_osqp_solve(session, p->p_data, p->q_vec, p->a_data, p->l_vec, p->u_vec, p->inputs, xy_out,
                                       info);
  return solved == 0 ? 0 : (solved < 0 ? -3 : 100 + solved);
}

}  // extern "C"

// ---------------------------------------------------------------------------------------------
// Every SQP pass of one update and its final rollout in one call (service/native_sqp.py): what
// service.mpc.Mpc.update's loop does with the fused pass above, the same calls in the same order,
//
//     roll 0 (derivatives + chart model)
//     for k in 0 .. passes-1:  knots of roll k finite?  pass k + solve  QP ok?
//                              inputs of roll k+1 = clip(x_k, -u_max, u_max)
//                              roll k+1 (with the chart model unless k is the last pass)
//                              knots finite?  k+1 good passes
//
// Rollout k lives in rollouts + k * rollout_size (service.native.Layout); pass k writes its
// arrays into outs + k * out_size, its [x, y] into xy + k * xy_size and its outcome (the eight
// values of archer_osqp_solve) into info + 8 k.
extern "C" int archer_rollout_run(void* handle, int n, int derivatives, double* buffer, const int32_t* modes,
                                  const int32_t* impacts, char* error, int error_size);

extern "C" {

enum ArcherSqpStop { kSqpDone = 0, kSqpRolloutNonFinite = 1, kSqpQpFailed = 2, kSqpPassRefused = 3 };

struct ArcherSqp {
  int n, nu, passes, n_copies;
  int64_t rollout_size;          // doubles per rollout buffer
  int64_t inputs_at;             // where a rollout's inputs (n, nu) start in its buffer
  int64_t knots_at, knots_size;  // its knots (qs and vs, adjacent)
  const int64_t* copies;         // (n_copies, 2) [start, size]: rollout 0's regions every rollout starts from
  const int64_t* in_at;          // (10) a_mat b_mat f_vec z rot dts impact_rows impact_v_plus impact_z pre_v
  int64_t out_size;              // doubles per pass output
  const int64_t* out_at;         // (10) ad bd cd q_stage r_stage p_data q_vec a_data l_vec u_vec
  int64_t xy_size;               // the QP's variables + constraints
  void* rollout;                 // archer_rollout_new's kernel
  const int32_t* modes;          // (n) the schedule's codes
  const int32_t* impacts;        // (n)
  ArcherOsqp* session;           // a session holding the builder's pattern
  ArcherQpPass* pass;            // sizes, scratch and the update's horizon set; its buffer pointers are set here
  const double* u_max;           // (nu) N m
  double* rollouts;              // (passes + 1, rollout_size), rollout 0's inputs filled
  double* outs;                  // (passes, out_size)
  double* xy;                    // (passes, xy_size)
  double* info;                  // (passes, 8)
  double* seconds;               // (passes, 2) each pass's model / QP seconds (its `seconds`)
  double* walls;                 // (2 passes + 1) wall seconds: the rollouts, then the passes
  int32_t* outcome;              // (4) good passes, QPs solved, ArcherSqpStop, detail
  char* error;
  int error_size;
};

// 0 with the outcome written, or -1 when a rollout threw (the message in `error`).
int archer_sqp_run(const ArcherSqp* s) {
  using clock = std::chrono::steady_clock;
  ArcherQpPass* p = s->pass;
  const int nv = s->n * s->nu;
  int32_t* outcome = s->outcome;
  outcome[0] = outcome[1] = outcome[2] = outcome[3] = 0;
  auto finite = [s](const double* buffer) {
    const double* knots = buffer + s->knots_at;
    for (int64_t i = 0; i < s->knots_size; ++i)
      if (!std::isfinite(knots[i])) return false;
    return true;
  };
  auto roll = [s](int k, int derivatives) {
    double* buffer = s->rollouts + k * s->rollout_size;
    const double* first = s->rollouts;
    for (int c = 0; c < s->n_copies && k > 0; ++c)
      std::memcpy(buffer + s->copies[2 * c], first + s->copies[2 * c], sizeof(double) * s->copies[2 * c + 1]);
    const auto t0 = clock::now();
    const int status = archer_rollout_run(s->rollout, s->n, derivatives, buffer, s->modes, s->impacts, s->error,
                                          s->error_size);
    s->walls[k] = std::chrono::duration<double>(clock::now() - t0).count();
    return status;
  };
  if (roll(0, 2) != 0) return -1;
  for (int k = 0; k < s->passes; ++k) {
    double* buffer = s->rollouts + k * s->rollout_size;
    if (!finite(buffer)) {
      outcome[2] = kSqpRolloutNonFinite;
      outcome[3] = k;
      return 0;
    }
    const double** in[10] = {&p->a_mat, &p->b_mat, &p->f_vec, &p->z, &p->rot, &p->dts, &p->impact_rows,
                             &p->impact_v_plus, &p->impact_z, &p->pre_v};
    for (int i = 0; i < 10; ++i) *in[i] = buffer + s->in_at[i];
    p->inputs = buffer + s->inputs_at;
    double* out = s->outs + k * s->out_size;
    double** outs[10] = {&p->ad, &p->bd, &p->cd, &p->q_stage, &p->r_stage, &p->p_data, &p->q_vec, &p->a_data,
                         &p->l_vec, &p->u_vec};
    for (int i = 0; i < 10; ++i) *outs[i] = out + s->out_at[i];
    p->seconds = s->seconds + 2 * k;
    double* xy = s->xy + k * s->xy_size;
    double* info = s->info + 8 * k;
    const auto t0 = clock::now();
    const int status = archer_qp_pass_solve(p, s->session, xy, info);
    s->walls[s->passes + 1 + k] = std::chrono::duration<double>(clock::now() - t0).count();
    if (status != 0) {
      outcome[2] = kSqpPassRefused;
      outcome[3] = status;
      return 0;
    }
    outcome[1] = k + 1;
    if (info[7] == 0.0) {
      outcome[2] = kSqpQpFailed;
      outcome[3] = k;
      return 0;
    }
    double* next = s->rollouts + (k + 1) * s->rollout_size;
    double* candidate = next + s->inputs_at;
    for (int i = 0; i < nv; ++i) {
      const double u = s->u_max[i % s->nu];
      candidate[i] = std::min(std::max(xy[i], -u), u);
    }
    if (roll(k + 1, k == s->passes - 1 ? 0 : 2) != 0) return -1;
    if (!finite(next)) {
      outcome[2] = kSqpRolloutNonFinite;
      outcome[3] = k + 1;
      return 0;
    }
    outcome[0] = k + 1;
  }
  return 0;
}

}  // extern "C"
