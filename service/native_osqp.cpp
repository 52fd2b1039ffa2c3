// The MPC's screened QP solve in one call (service/native_osqp.py loads it with ctypes): what
// service.qp_solver.ScreenedQpSolver does with two osqp.OSQP objects, against the same compiled
// OSQP the osqp Python package runs (its extension module exports OSQP's C API; the session
// resolves it at runtime with dlopen/dlsym, so nothing is linked and no OSQP is bundled).
//
// Per solve, as the Python reference does:
// 1. the relaxed QP (A's rows 0 … m_top−1 and their bounds) on its own OSQP solver, l and u
//    clipped to ±OSQP_INFTY: set up on the first solve of a pattern (and after a failed solve),
//    else the values updated (q, l, u, P, and A only when its values changed), x0 as a primal
//    warm start;
// 2. if it solved (status solved, x finite) and A[m_top:] x lies within the screened rows'
//    bounds, its solution is the full QP's (y padded with zeros); the row products are summed
//    in the entries' order, as numpy.bincount does;
// 3. else the full QP on a second solver (the same steps); iterations, times summed.
//
// OSQPInt and OSQPFloat are fixed by the wheel's build (osqp_configure.h, not shipped): int32
// and double, unpacked settings. The session checks that against the library's own defaults
// (archer_osqp_new) and refuses otherwise. The declarations below are the subset of OSQP 1.x's
// public headers (osqp_api_types.h, osqp_api_functions.h) the session uses.
#include <dlfcn.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstddef>
#include <cstdint>
#include <cstdio>
#include <cstring>
#include <type_traits>
#include <vector>

namespace {

using OSQPInt = int;
using OSQPFloat = double;

struct OSQPCscMatrix {
  OSQPInt m, n;
  OSQPInt* p;
  OSQPInt* i;
  OSQPFloat* x;
  OSQPInt nzmax, nz, owned;
};

struct OSQPSettings {
  OSQPInt device;
  int linsys_solver;
  OSQPInt allocate_solution, verbose, profiler_level, warm_starting, scaling, polishing;
  OSQPFloat rho;
  OSQPInt rho_is_vec;
  OSQPFloat sigma, alpha;
  OSQPInt cg_max_iter, cg_tol_reduction;
  OSQPFloat cg_tol_fraction;
  int cg_precond;
  OSQPInt adaptive_rho, adaptive_rho_interval;
  OSQPFloat adaptive_rho_fraction, adaptive_rho_tolerance;
  OSQPInt max_iter;
  OSQPFloat eps_abs, eps_rel, eps_prim_inf, eps_dual_inf;
  OSQPInt scaled_termination, check_termination, check_dualgap;
  OSQPFloat time_limit, delta;
  OSQPInt polish_refine_iter;
};
// The offsets read back from the wheel's osqp_set_default_settings (rho 0.1, sigma 1e-6,
// max_iter 4000, check_termination 25, delta 1e-6, polish_refine_iter 3).
static_assert(offsetof(OSQPSettings, rho) == 32 && offsetof(OSQPSettings, sigma) == 48, "OSQPSettings layout");
static_assert(offsetof(OSQPSettings, max_iter) == 112 && offsetof(OSQPSettings, check_termination) == 156,
              "OSQPSettings layout");
static_assert(offsetof(OSQPSettings, delta) == 176 && offsetof(OSQPSettings, polish_refine_iter) == 184,
              "OSQPSettings layout");

struct OSQPInfo {
  char status[32];
  OSQPInt status_val, status_polish;
  OSQPFloat obj_val, dual_obj_val, prim_res, dual_res, duality_gap;
  OSQPInt iter, rho_updates;
  OSQPFloat rho_estimate, setup_time, solve_time, update_time, polish_time, run_time, primdual_int, rel_kkt_error;
};

struct OSQPSolution {
  OSQPFloat *x, *y, *prim_inf_cert, *dual_inf_cert;
};

struct OSQPSolver {
  OSQPSettings* settings;
  OSQPSolution* solution;
  OSQPInfo* info;
  void* work;
};

constexpr OSQPInt kSolved = 1;        // OSQP_SOLVED
constexpr double kInfinity = 1e30;    // OSQP_INFTY

struct Api {
  void (*set_default_settings)(OSQPSettings*);
  OSQPInt (*setup)(OSQPSolver**, const OSQPCscMatrix*, const OSQPFloat*, const OSQPCscMatrix*, const OSQPFloat*,
                   const OSQPFloat*, OSQPInt, OSQPInt, const OSQPSettings*);
  OSQPInt (*update_data_vec)(OSQPSolver*, const OSQPFloat*, const OSQPFloat*, const OSQPFloat*);
  OSQPInt (*update_data_mat)(OSQPSolver*, const OSQPFloat*, const OSQPInt*, OSQPInt, const OSQPFloat*,
                             const OSQPInt*, OSQPInt);
  OSQPInt (*warm_start)(OSQPSolver*, const OSQPFloat*, const OSQPFloat*);
  OSQPInt (*solve)(OSQPSolver*);
  OSQPInt (*cleanup)(OSQPSolver*);
};

// One solve's outcome (the fields of service.qp_problem.QpSolution but x and y).
struct Outcome {
  OSQPInt status = 0, iterations = 0;
  double prim_res = NAN, dual_res = NAN, solve_ms = 0, osqp_ms = 0;
  bool ok = false;
};

// One OSQP solver of a fixed pattern (service.qp_solver.QpSolver).
struct Solver {
  OSQPSolver* s = nullptr;
  int n = 0, m = 0;
  std::vector<OSQPInt> p_indptr, p_indices, a_indptr, a_indices;
  std::vector<double> a_prev, l_clip, u_clip;
  long setups = 0, a_unchanged = 0;

  void reset(const Api& api) {
    if (s != nullptr) api.cleanup(s);
    s = nullptr;
    a_prev.clear();
  }

  // Returns OSQP's setup error (> 0) or 0; the outcome in `out`, the iterate in s->solution.
  OSQPInt run(const Api& api, const OSQPSettings& settings, const double* p_data, const double* q,
              const double* a_data, const double* l, const double* u, const double* x0, Outcome& out) {
    auto start = std::chrono::steady_clock::now();
    const bool fresh = s == nullptr;
    const size_t a_nnz = a_indices.size();
    for (int r = 0; r < m; ++r) {  // np.maximum / np.minimum with ±OSQP_INFTY (NaN stays NaN)
      l_clip[r] = std::isnan(l[r]) || l[r] > -kInfinity ? l[r] : -kInfinity;
      u_clip[r] = std::isnan(u[r]) || u[r] < kInfinity ? u[r] : kInfinity;
    }
    if (fresh) {
      OSQPCscMatrix P{n, n, p_indptr.data(), p_indices.data(), const_cast<double*>(p_data),
                      static_cast<OSQPInt>(p_indices.size()), -1, 0};
      OSQPCscMatrix A{m, n, a_indptr.data(), a_indices.data(), const_cast<double*>(a_data),
                      static_cast<OSQPInt>(a_nnz), -1, 0};
      OSQPInt err = api.setup(&s, &P, q, &A, l_clip.data(), u_clip.data(), m, n, &settings);
      if (err != 0) {
        if (s != nullptr) api.cleanup(s);
        s = nullptr;
        return err;
      }
      a_prev.assign(a_data, a_data + a_nnz);
      ++setups;
    } else {
      api.update_data_vec(s, q, l_clip.data(), u_clip.data());
      bool same = true;
      for (size_t k = 0; k < a_nnz && same; ++k) same = a_data[k] == a_prev[k];
      const OSQPInt p_nnz = static_cast<OSQPInt>(p_indices.size());
      if (same) {
        ++a_unchanged;
        api.update_data_mat(s, p_data, nullptr, p_nnz, nullptr, nullptr, 0);
      } else {
        std::memcpy(a_prev.data(), a_data, a_nnz * sizeof(double));
        api.update_data_mat(s, p_data, nullptr, p_nnz, a_data, nullptr, static_cast<OSQPInt>(a_nnz));
      }
    }
    if (x0 != nullptr) api.warm_start(s, x0, nullptr);
    api.solve(s);
    const OSQPInfo& info = *s->info;
    out.status = info.status_val;
    out.iterations = info.iter;
    out.prim_res = info.prim_res;
    out.dual_res = info.dual_res;
    out.osqp_ms = ((fresh ? info.setup_time : info.update_time) + info.solve_time + info.polish_time) * 1e3;
    bool finite = true;
    const double* x = s->solution->x;
    for (int k = 0; k < n; ++k) finite = finite && std::isfinite(x[k]);
    out.ok = out.status == kSolved && finite;
    out.solve_ms = std::chrono::duration<double, std::milli>(std::chrono::steady_clock::now() - start).count();
    return 0;
  }
};

}  // namespace

extern "C" {

struct ArcherOsqp {
  void* handle = nullptr;
  Api api{};
  OSQPSettings settings{};
  int n = 0, m_full = 0, m_top = 0;
  Solver relaxed, full;
  std::vector<int64_t> top_take, bottom_take, bottom_rows, bottom_cols;
  std::vector<double> a_top, l_top, u_top, ax;
  long full_solves = 0;
};

// The session on the OSQP of the extension module at `path` (already loaded by Python: reused).
// NULL with the reason in `err` when the library or a symbol is missing or its settings layout
// is not the one declared here.
ArcherOsqp* archer_osqp_new(const char* path, char* err, int err_len) {
  void* handle = dlopen(path, RTLD_NOW | RTLD_NOLOAD);
  if (handle == nullptr) handle = dlopen(path, RTLD_NOW | RTLD_LOCAL);
  if (handle == nullptr) {
    std::snprintf(err, err_len, "dlopen(%s): %s", path, dlerror());
    return nullptr;
  }
  auto* session = new ArcherOsqp();
  session->handle = handle;
  Api& api = session->api;
  const char* missing = nullptr;
  auto resolve = [&](auto& fn, const char* name) {
    fn = reinterpret_cast<std::remove_reference_t<decltype(fn)>>(dlsym(handle, name));
    if (fn == nullptr && missing == nullptr) missing = name;
  };
  resolve(api.set_default_settings, "osqp_set_default_settings");
  resolve(api.setup, "osqp_setup");
  resolve(api.update_data_vec, "osqp_update_data_vec");
  resolve(api.update_data_mat, "osqp_update_data_mat");
  resolve(api.warm_start, "osqp_warm_start");
  resolve(api.solve, "osqp_solve");
  resolve(api.cleanup, "osqp_cleanup");
  if (missing != nullptr) {
    std::snprintf(err, err_len, "%s: no symbol %s", path, missing);
    dlclose(handle);
    delete session;
    return nullptr;
  }
  OSQPSettings& s = session->settings;
  api.set_default_settings(&s);
  if (!(s.rho == 0.1 && s.sigma == 1e-6 && s.max_iter == 4000 && s.check_termination == 25 && s.delta == 1e-6 &&
        s.polish_refine_iter == 3 && s.eps_abs == 1e-3 && s.eps_prim_inf == 1e-4)) {
    std::snprintf(err, err_len, "%s: OSQP's default settings do not read back at the int32/double offsets", path);
    dlclose(handle);
    delete session;
    return nullptr;
  }
  return session;
}

// One setting by its osqp.OSQP.setup keyword; -1 for a name this session does not carry.
int archer_osqp_setting(ArcherOsqp* session, const char* name, double value) {
  OSQPSettings& s = session->settings;
  const auto as_int = static_cast<OSQPInt>(value);
  if (std::strcmp(name, "eps_abs") == 0) s.eps_abs = value;
  else if (std::strcmp(name, "eps_rel") == 0) s.eps_rel = value;
  else if (std::strcmp(name, "max_iter") == 0) s.max_iter = as_int;
  else if (std::strcmp(name, "polishing") == 0) s.polishing = as_int;
  else if (std::strcmp(name, "warm_starting") == 0) s.warm_starting = as_int;
  else if (std::strcmp(name, "adaptive_rho") == 0) s.adaptive_rho = as_int;
  else if (std::strcmp(name, "check_termination") == 0) s.check_termination = as_int;
  else if (std::strcmp(name, "scaling") == 0) s.scaling = as_int;
  else if (std::strcmp(name, "verbose") == 0) s.verbose = as_int;
  else return -1;
  return 0;
}

// A QP pattern (int64 CSC arrays: P upper triangle n × n, A m_full × n) and the screened rows
// from m_top on; forgets both solvers. -1 for an index out of range or column pointers that
// do not start at 0, decrease or end elsewhere than at the entry count.
int archer_osqp_pattern(ArcherOsqp* session, int n, int m_full, int m_top, int64_t p_nnz, const int64_t* p_indptr,
                        const int64_t* p_indices, int64_t a_nnz, const int64_t* a_indptr, const int64_t* a_indices) {
  if (n <= 0 || m_full < 0 || m_top < 0 || m_top > m_full || p_indptr[0] != 0 || a_indptr[0] != 0 ||
      p_indptr[n] != p_nnz || a_indptr[n] != a_nnz)
    return -1;
  for (int c = 0; c < n; ++c)
    if (p_indptr[c + 1] < p_indptr[c] || a_indptr[c + 1] < a_indptr[c]) return -1;
  for (int64_t k = 0; k < p_nnz; ++k)
    if (p_indices[k] < 0 || p_indices[k] >= n) return -1;
  for (int64_t k = 0; k < a_nnz; ++k)
    if (a_indices[k] < 0 || a_indices[k] >= m_full) return -1;
  session->relaxed.reset(session->api);
  session->full.reset(session->api);
  session->n = n;
  session->m_full = m_full;
  session->m_top = m_top;
  Solver& full = session->full;
  Solver& relaxed = session->relaxed;
  full.n = relaxed.n = n;
  full.m = m_full;
  relaxed.m = m_top;
  full.p_indptr.assign(p_indptr, p_indptr + n + 1);
  full.p_indices.assign(p_indices, p_indices + p_nnz);
  full.a_indptr.assign(a_indptr, a_indptr + n + 1);
  full.a_indices.assign(a_indices, a_indices + a_nnz);
  relaxed.p_indptr = full.p_indptr;
  relaxed.p_indices = full.p_indices;
  relaxed.a_indptr.assign(1, 0);
  relaxed.a_indices.clear();
  session->top_take.clear();
  session->bottom_take.clear();
  session->bottom_rows.clear();
  session->bottom_cols.clear();
  for (int c = 0; c < n; ++c) {
    for (int64_t k = a_indptr[c]; k < a_indptr[c + 1]; ++k) {
      if (a_indices[k] < m_top) {
        session->top_take.push_back(k);
        relaxed.a_indices.push_back(static_cast<OSQPInt>(a_indices[k]));
      } else {
        session->bottom_take.push_back(k);
        session->bottom_rows.push_back(a_indices[k] - m_top);
        session->bottom_cols.push_back(c);
      }
    }
    relaxed.a_indptr.push_back(static_cast<OSQPInt>(relaxed.a_indices.size()));
  }
  full.l_clip.assign(m_full, 0.0);
  full.u_clip.assign(m_full, 0.0);
  relaxed.l_clip.assign(m_top, 0.0);
  relaxed.u_clip.assign(m_top, 0.0);
  session->a_top.assign(session->top_take.size(), 0.0);
  session->ax.assign(m_full - m_top, 0.0);
  return 0;
}

// Solve the QP of the session's pattern (values p_data, q, a_data, l, u; x0 NULL for none) as
// service.qp_solver.ScreenedQpSolver.solve does. Writes [x (n), y (m_full)] to xy_out and
// info = [status, iterations, primal residual, dual residual, solve ms, OSQP ms, screened,
// ok (status solved and x finite)]. Returns 0, or OSQP's setup error code (> 0; nothing written), or -1 without a
// pattern.
int archer_osqp_solve(ArcherOsqp* session, const double* p_data, const double* q, const double* a_data,
                      const double* l, const double* u, const double* x0, double* xy_out, double* info) {
  if (session->n <= 0) return -1;
  const Api& api = session->api;
  const int n = session->n, m_top = session->m_top, m_full = session->m_full;
  double* x_out = xy_out;
  double* y_out = xy_out + n;
  Outcome first, second;
  bool screened = false, full_solve = true;
  if (m_top < m_full) {
    for (size_t k = 0; k < session->top_take.size(); ++k) session->a_top[k] = a_data[session->top_take[k]];
    OSQPInt err = session->relaxed.run(api, session->settings, p_data, q, session->a_top.data(), l, u, x0, first);
    if (err != 0) return err;
    if (first.ok) {
      const double* x = session->relaxed.s->solution->x;
      double* ax = session->ax.data();
      std::fill(session->ax.begin(), session->ax.end(), 0.0);
      for (size_t k = 0; k < session->bottom_take.size(); ++k)
        ax[session->bottom_rows[k]] += a_data[session->bottom_take[k]] * x[session->bottom_cols[k]];
      screened = true;
      for (int r = 0; r < m_full - m_top && screened; ++r)
        screened = ax[r] >= l[m_top + r] && ax[r] <= u[m_top + r];
    } else {
      session->relaxed.reset(api);
    }
    if (screened) {
      full_solve = false;
      const OSQPSolution& sol = *session->relaxed.s->solution;
      std::memcpy(x_out, sol.x, n * sizeof(double));
      std::memcpy(y_out, sol.y, m_top * sizeof(double));
      std::fill(y_out + m_top, y_out + m_full, 0.0);
    }
  }
  if (full_solve) {
    if (m_top < m_full) ++session->full_solves;
    OSQPInt err = session->full.run(api, session->settings, p_data, q, a_data, l, u, x0, second);
    if (err != 0) return err;
    const OSQPSolution& sol = *session->full.s->solution;
    std::memcpy(x_out, sol.x, n * sizeof(double));
    std::memcpy(y_out, sol.y, m_full * sizeof(double));
    if (!second.ok) session->full.reset(api);
  }
  const Outcome& out = full_solve ? second : first;
  info[0] = out.status;
  info[1] = out.iterations + (full_solve ? first.iterations : 0);
  info[2] = out.prim_res;
  info[3] = out.dual_res;
  info[4] = out.solve_ms + (full_solve ? first.solve_ms : 0.0);
  info[5] = out.osqp_ms + (full_solve ? first.osqp_ms : 0.0);
  info[6] = screened ? 1.0 : 0.0;
  info[7] = out.ok ? 1.0 : 0.0;
  return 0;
}

// Counters: [relaxed setups, full setups, relaxed A unchanged, full A unchanged, full solves].
void archer_osqp_counters(const ArcherOsqp* session, int64_t* out) {
  out[0] = session->relaxed.setups;
  out[1] = session->full.setups;
  out[2] = session->relaxed.a_unchanged;
  out[3] = session->full.a_unchanged;
  out[4] = session->full_solves;
}

void archer_osqp_free(ArcherOsqp* session) {
  if (session == nullptr) return;
  session->relaxed.reset(session->api);
  session->full.reset(session->api);
  // the extension module stays loaded (Python holds it); dlclose drops this session's reference
  dlclose(session->handle);
  delete session;
}

}  // extern "C"
