// The MPC's hybrid rollout in C++ (service/native.py loads it with ctypes).
//
// One call runs service.mpc.Mpc.rollout's loop: per node k, the generalized force's foot
// entry tau_l = -k l - b l' + f_k (the wheel torques from the inputs), the acceleration
// (flight: ABA; ground: constrained dynamics, foot pinned), optionally its analytic
// derivatives (the next linearization's Pinocchio pass), the semi-implicit Lie-Euler step
//     v+ = v + a dt,   q+ = integrate(q, v+ dt),   p+ = p + R(q) v+_lin dt,
// and at a scheduled impact the hard stop l = max(l, 0), the pre-impact state, and the
// impact map (touchdown: impulse dynamics, zero restitution; lift-off:
// v+ = v - y l' / y_l with y = M^-1 e from the gravity-free ABA at v = 0, tau = e).
// With the derivatives it also assembles the linearization about the rollout in the charts
// (service.linearize.assemble_nodes; service.chart for the chart maps): the knots' chart
// states z and rotations, per node the continuous model (A, B, f) of z, and at each impact
// the velocity rows of its map (service.linearize.impact_velocity_rows: the impulse-dynamics
// derivatives at touchdown, the gravity-free ABA derivatives at lift-off).
// The Python code does the same operations with the same Pinocchio functions; the tests
// hold the two equal knot by knot and node by node.
//
// All arrays live in one C-contiguous buffer per rollout (numpy's row-major; layout below).
#include <pinocchio/algorithm/aba-derivatives.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/constrained-dynamics-derivatives.hpp>
#include <pinocchio/algorithm/constrained-dynamics.hpp>
#include <pinocchio/algorithm/impulse-dynamics-derivatives.hpp>
#include <pinocchio/algorithm/impulse-dynamics.hpp>
#include <pinocchio/algorithm/joint-configuration.hpp>
#include <pinocchio/multibody.hpp>
#include <pinocchio/serialization.hpp>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <exception>
#include <string>

namespace pin = pinocchio;

namespace {

using RowMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using RowMatrix3 = Eigen::Matrix<double, 3, 3, Eigen::RowMajor>;
using Clock = std::chrono::steady_clock;

constexpr int kNz = 20;  // the chart state z (service/chart.py)
constexpr int kNu = 3;   // wheel torques

constexpr int kFlight = 0;      // mode codes (service/native.py MODE_CODES)
constexpr int kTouchdown = 1;   // impact codes (service/native.py IMPACT_CODES); 0: none
constexpr int kLiftoff = 2;

struct Rollout {
  pin::Model model;
  pin::Model model_zero_gravity;
  pin::Data data;
  pin::Data data_zero_gravity;
  pin::RigidConstraintModelVector contact_models;
  pin::RigidConstraintDataVector contact_datas;
  pin::ProximalSettings prox{1e-12, 0.0, 1};
  int foot_q = 0;
  int foot_v = 0;
  int32_t wheel_q[3] = {0, 0, 0};  // cos(theta_i) entries of q (sin follows)
  int32_t wheel_v[3] = {0, 0, 0};
  int32_t perm[10] = {0, 1, 2, 3, 4, 5, 0, 0, 0, 0};  // z[10 + j] = v[perm[j]] (RobotModel.perm)
  double stiffness = 0.0;  // k, N/m
  double damping = 0.0;    // b, N s/m
  // scratch vectors of the explicitly instantiated argument type (no per-step allocation)
  Eigen::VectorXd q, v, tau, dv, q_next, zeros, foot_unit;
  Eigen::MatrixXd dvp_dq, dvp_dv;  // an impact map's derivatives
};

void set_error(char* error, int error_size, const std::string& message) {
  if (error != nullptr && error_size > 0) std::snprintf(error, static_cast<size_t>(error_size), "%s", message.c_str());
}

Eigen::Matrix3d skew(const Eigen::Vector3d& w) {
  Eigen::Matrix3d m;
  m << 0.0, -w[2], w[1], w[2], 0.0, -w[0], -w[1], w[0], 0.0;
  return m;
}

// xi = log(base^-1 (x) q) (rad, |xi| <= pi): base (w, x, y, z), q_xyzw Pinocchio's order
// (service.chart.chart_xi_batch: the w >= 0 hemisphere, the series below |v| = 1e-6).
Eigen::Vector3d chart_xi(const double* q_xyzw, const double* base_wxyz) {
  const Eigen::Quaterniond base(base_wxyz[0], base_wxyz[1], base_wxyz[2], base_wxyz[3]);
  const Eigen::Quaterniond q(q_xyzw[3], q_xyzw[0], q_xyzw[1], q_xyzw[2]);
  Eigen::Quaterniond rel = base.conjugate() * q;
  if (rel.w() < 0.0) rel.coeffs() = -rel.coeffs();
  const double w = rel.w();
  const Eigen::Vector3d vec = rel.vec();
  const double norm = vec.norm();
  const double k = norm < 1e-6 ? 2.0 / w * (1.0 - norm * norm / (3.0 * w * w)) : 2.0 * std::atan2(norm, w) / norm;
  return k * vec;
}

// Jr(xi), Jr(xi)^-1 and D = d(Jr^-1 omega)/d xi (service.chart.chart_jacobians: the same
// formulas and series switches).
void chart_jacobians(const Eigen::Vector3d& xi, const Eigen::Vector3d& omega, Eigen::Matrix3d& jr,
                     Eigen::Matrix3d& jinv, Eigen::Matrix3d& d) {
  const double t2 = xi.squaredNorm(), xw = xi.dot(omega), theta = std::sqrt(t2);
  double a, b;
  if (theta < 1e-3) {
    a = 0.5 - t2 / 24.0;
    b = 1.0 / 6.0 - t2 / 120.0;
  } else {
    a = (1.0 - std::cos(theta)) / t2;
    b = (theta - std::sin(theta)) / (t2 * theta);
  }
  double c, dc;  // c(theta) = 1/theta^2 - cot(theta/2)/(2 theta) and c'(theta)/theta
  if (theta < 0.1) {
    c = 1.0 / 12.0 + t2 / 720.0 + t2 * t2 / 30240.0;
    dc = 1.0 / 360.0 + t2 / 7560.0 + t2 * t2 / 201600.0;
  } else {
    const double inv_t = 1.0 / theta, inv_t2 = inv_t * inv_t, sin_half = std::sin(0.5 * theta);
    const double half_cot_over_t = 0.5 * std::cos(0.5 * theta) / sin_half * inv_t;
    c = inv_t2 - half_cot_over_t;
    dc = (-2.0 * inv_t2 + 0.25 / (sin_half * sin_half) + half_cot_over_t) * inv_t2;
  }
  const Eigen::Matrix3d outer = xi * xi.transpose(), sx = skew(xi), eye = Eigen::Matrix3d::Identity();
  jr = b * outer - a * sx + (1.0 - b * t2) * eye;
  jinv = c * outer + 0.5 * sx + (1.0 - c * t2) * eye;
  const Eigen::Vector3d h = dc * (xi * xw - omega * t2) - 2.0 * c * omega;
  d = (c * xi) * omega.transpose() + h * xi.transpose() - 0.5 * skew(omega) + c * xw * eye;
}

// The knots' chart states z (n+1, 20) and rotations (n+1, 3, 3), and the nodes' continuous
// chart models (service.linearize.assemble_nodes): with the rows of
// z' = [R v_lin, Jr^-1 omega, theta', l', v'],
//   A[0:3, 3:6] = -R [v_lin]x Jr,  A[0:3, 10:13] = R,  A[3:6, 3:6] = D,  A[3:6, 13:16] = Jr^-1,
//   A[6:10, 16:20] = I, and the velocity rows from Pinocchio's derivatives taken to the chart
//   (columns dv'/dq [R^T | Jr | wheels | l] with the spring -k and the damper -b on the l and
//   l' columns, dv'/dv reordered), B the wheel columns of dv'/dtau, f = z' at the node.
void assemble(const Rollout& r, ptrdiff_t n, const double* qs, const double* vs, const double* bases,
              const double* acc, const double* da_dq, const double* da_dv, const double* da_dtau, double* z,
              double* rot, double* a_mat, double* b_mat, double* f_vec) {
  const ptrdiff_t nq = r.model.nq, nv = r.model.nv;
  const int32_t* perm = r.perm;
  for (ptrdiff_t k = 0; k <= n; ++k) {
    const double* q = qs + k * nq;
    const double* v = vs + k * nv;
    double* zk = z + k * kNz;
    const Eigen::Vector3d xi = chart_xi(q + 3, bases + 4 * k);
    for (int j = 0; j < 3; ++j) {
      zk[j] = q[j];
      zk[3 + j] = xi[j];
      zk[6 + j] = std::atan2(q[r.wheel_q[j] + 1], q[r.wheel_q[j]]);
    }
    zk[9] = q[r.foot_q];
    for (int j = 0; j < 10; ++j) zk[10 + j] = v[perm[j]];
    const Eigen::Quaterniond orientation(q[6], q[3], q[4], q[5]);
    Eigen::Map<RowMatrix3>(rot + 9 * k) = orientation.toRotationMatrix();
  }
  for (ptrdiff_t k = 0; k < n; ++k) {
    const double* v = vs + k * nv;
    const Eigen::Map<const RowMatrix3> rk(rot + 9 * k);
    const Eigen::Map<const Eigen::Vector3d> xi(z + k * kNz + 3), v_lin(v), omega(v + 3);
    Eigen::Matrix3d jr, jinv, d;
    chart_jacobians(xi, omega, jr, jinv, d);
    using RowMatrixZ = Eigen::Matrix<double, kNz, kNz, Eigen::RowMajor>;
    Eigen::Map<RowMatrixZ> a(a_mat + k * kNz * kNz);
    a.setZero();
    a.block<3, 3>(0, 3) = -(rk * skew(v_lin) * jr);
    a.block<3, 3>(0, 10) = rk;
    a.block<3, 3>(3, 3) = d;
    a.block<3, 3>(3, 13) = jinv;
    a.block<4, 4>(6, 16).setIdentity();
    const Eigen::Map<const RowMatrix> dq(da_dq + k * nv * nv, nv, nv), dvel(da_dv + k * nv * nv, nv, nv),
        dtau(da_dtau + k * nv * nv, nv, nv);
    const Eigen::Matrix3d rt = rk.transpose();
    for (int row = 0; row < 10; ++row) {
      const int i = perm[row];  // Pinocchio's row of z's velocity entry 10 + row
      auto out = a.row(10 + row);
      out.segment<3>(0) = dq.row(i).segment<3>(0) * rt;
      out.segment<3>(3) = dq.row(i).segment<3>(3) * jr;
      for (int j = 6; j < 10; ++j) out[j] = dq(i, perm[j]);
      out[9] -= r.stiffness * dtau(i, r.foot_v);
      for (int j = 0; j < 10; ++j) out[10 + j] = dvel(i, perm[j]);
      out[19] -= r.damping * dtau(i, r.foot_v);
      for (int j = 0; j < kNu; ++j) b_mat[k * kNz * kNu + (10 + row) * kNu + j] = dtau(i, r.wheel_v[j]);
      f_vec[k * kNz + 10 + row] = acc[k * nv + i];
    }
    for (int row = 0; row < 10; ++row)
      for (int j = 0; j < kNu; ++j) b_mat[k * kNz * kNu + row * kNu + j] = 0.0;
    Eigen::Map<Eigen::Vector3d>(f_vec + k * kNz) = rk * v_lin;
    Eigen::Map<Eigen::Vector3d>(f_vec + k * kNz + 3) = jinv * omega;
    for (int j = 6; j < 10; ++j) f_vec[k * kNz + j] = v[perm[j]];
  }
}

// The velocity rows of an impact map in the chart of its step (service.linearize.
// impact_velocity_rows): from dv+/dq (Pinocchio's tangent) and dv+/dv at the pre-impact
// configuration q (its chart coordinates about `base` in z_config (10)), rows (10, 20) in z's
// order [dv+/dq [R^T | Jr | wheels | l] | dv+/dv], and v+ (10) in z's order.
void impact_rows(const Rollout& r, const Eigen::MatrixXd& dvp_dq, const Eigen::MatrixXd& dvp_dv,
                 const Eigen::VectorXd& v_plus, const Eigen::VectorXd& q, const double* base, double* rows,
                 double* v_plus_z, double* z_config) {
  const int32_t* perm = r.perm;
  const Eigen::Vector3d xi = chart_xi(q.data() + 3, base);
  for (int j = 0; j < 3; ++j) {
    z_config[j] = q[j];
    z_config[3 + j] = xi[j];
    z_config[6 + j] = std::atan2(q[r.wheel_q[j] + 1], q[r.wheel_q[j]]);
  }
  z_config[9] = q[r.foot_q];
  Eigen::Matrix3d jr, jinv, d;
  chart_jacobians(xi, Eigen::Vector3d::Zero(), jr, jinv, d);
  const Eigen::Quaterniond orientation(q[6], q[3], q[4], q[5]);
  const Eigen::Matrix3d rt = orientation.toRotationMatrix().transpose();
  for (int row = 0; row < 10; ++row) {
    const int i = perm[row];
    Eigen::Map<Eigen::Matrix<double, 1, kNz>> out(rows + row * kNz);
    out.segment<3>(0) = dvp_dq.row(i).segment<3>(0) * rt;
    out.segment<3>(3) = dvp_dq.row(i).segment<3>(3) * jr;
    for (int j = 6; j < 10; ++j) out[j] = dvp_dq(i, perm[j]);
    for (int j = 0; j < 10; ++j) out[10 + j] = dvp_dv(i, perm[j]);
    v_plus_z[row] = v_plus[i];
  }
}

}  // namespace

extern "C" {

// Version of this C interface; service/native.py refuses a library of another version.
int archer_native_abi(void) { return 9; }

// A rollout kernel for the model serialized by pinocchio.Model.saveToString(), with the
// foot's 3D point contact at `contact_placement` (12 values: the rotation row-major, then
// the translation, m) in the frame of joint `foot_joint_id`, expressed
// LOCAL_WORLD_ALIGNED; `indices` (8): foot_q, foot_v, the wheels' cos entries wheel_q (3) and
// velocity entries wheel_v (3); spring k (N/m) and damper b (N s/m). The model must be the
// MPC's (nv = 10: the chart state z has 20 entries).
// Returns nullptr and a message in `error` on failure.
void* archer_rollout_new(const char* model_text, int foot_joint_id, const double* contact_placement,
                         const int32_t* indices, double stiffness, double damping, char* error, int error_size) {
  try {
    auto* r = new Rollout;
    pin::serialization::loadFromString(r->model, std::string(model_text));
    const int foot_q = indices[0], foot_v = indices[1];
    const int32_t* wheel_q = indices + 2;
    const int32_t* wheel_v = indices + 5;
    const auto outside = [](int32_t j, int size) { return j < 0 || j >= size; };
    if (r->model.nv != kNz / 2 || foot_joint_id <= 0 || foot_joint_id >= static_cast<int>(r->model.njoints) ||
        outside(foot_q, r->model.nq) || outside(foot_v, r->model.nv) ||
        std::any_of(wheel_q, wheel_q + 3, [&](int32_t j) { return outside(j + 1, r->model.nq); }) ||
        std::any_of(wheel_v, wheel_v + 3, [&](int32_t j) { return outside(j, r->model.nv); })) {
      delete r;
      set_error(error, error_size,
                "archer_rollout_new: not the MPC's model (nv = 10), or foot joint or indices out of its range");
      return nullptr;
    }
    r->model_zero_gravity = r->model;
    r->model_zero_gravity.gravity.setZero();
    r->data = pin::Data(r->model);
    r->data_zero_gravity = pin::Data(r->model_zero_gravity);
    Eigen::Matrix3d rotation;
    for (int i = 0; i < 3; ++i)
      for (int j = 0; j < 3; ++j) rotation(i, j) = contact_placement[3 * i + j];
    const Eigen::Vector3d translation(contact_placement[9], contact_placement[10], contact_placement[11]);
    pin::RigidConstraintModel contact(pin::CONTACT_3D, r->model, static_cast<pin::JointIndex>(foot_joint_id),
                                      pin::SE3(rotation, translation), pin::LOCAL_WORLD_ALIGNED);
    r->contact_models.push_back(contact);
    r->contact_datas.push_back(pin::RigidConstraintData(contact));
    pin::initConstraintDynamics(r->model, r->data, r->contact_models, r->contact_datas);
    r->foot_q = foot_q;
    r->foot_v = foot_v;
    std::copy(wheel_q, wheel_q + 3, r->wheel_q);
    std::copy(wheel_v, wheel_v + 3, r->wheel_v);
    std::copy(wheel_v, wheel_v + 3, r->perm + 6);
    r->perm[9] = foot_v;
    r->stiffness = stiffness;
    r->damping = damping;
    const int nq = r->model.nq, nv = r->model.nv;
    r->q.resize(nq);
    r->q_next.resize(nq);
    r->v.resize(nv);
    r->tau.resize(nv);
    r->dv.resize(nv);
    r->zeros = Eigen::VectorXd::Zero(nv);
    r->foot_unit = Eigen::VectorXd::Zero(nv);
    r->foot_unit[foot_v] = 1.0;
    return r;
  } catch (const std::exception& e) {
    set_error(error, error_size, std::string("archer_rollout_new: ") + e.what());
    return nullptr;
  }
}

void archer_rollout_free(void* handle) { delete static_cast<Rollout*>(handle); }


// The layout of one rollout's buffer (doubles, in this order; service/native.py Layout):
//   inputs:  qs (n+1, nq) with q0 in row 0 | vs (n+1, nv) with v0 in row 0 | inputs (n, 3) wheel
//            torques (N m) | forces (n) cable forces (N) | dts (n) s | bases (n+1, 4) chart
//            bases (w, x, y, z)
//   outputs: taus (n, nv) | acc (n, nv) | da_dq, da_dv, da_dtau (n, nv, nv) each | pre_q (n, nq)
//            | pre_v (n, nv) | z (n+1, 20) | rot (n+1, 3, 3) | A (n, 20, 20) | B (n, 20, 3)
//            | f (n, 20) | impact_rows (n, 10, 20) | impact_v_plus (n, 10) | impact_z (n, 10)
//            | linearize_s (1)
// One hybrid rollout of n nodes (see the file comment) in `buffer`. modes[k]: 0 flight,
// 1 ground; impacts[k]: 0 none, 1 touchdown, 2 lift-off at the end of step k.
// `derivatives` 1: acc and the da_* stacks receive v' and its derivatives at knots 0..n-1
// (Pinocchio's tangent and column order; in stance those of the constrained dynamics) and
// linearize_s their wall time (s); 2: also z and rot, the knots' chart states about `bases`
// and R(q), A, B, f, the nodes' continuous chart models, and at impact steps the impact map's
// velocity rows in the step's chart, its v+ and the chart coordinates z[0:10] of its
// configuration (service.linearize.impact_velocity_rows; their time in linearize_s too);
// 0: none of these (left untouched). pre_q/pre_v rows are written at impact steps only.
// Returns 0, or -1 with a message in `error` (a Pinocchio exception).
int archer_rollout_run(void* handle, int n, int derivatives, double* buffer, const int32_t* modes,
                       const int32_t* impacts, char* error, int error_size) {
  auto* r = static_cast<Rollout*>(handle);
  try {
    const ptrdiff_t nq = r->model.nq, nv = r->model.nv, nn = n;
    double* next = buffer;
    auto take = [&next](ptrdiff_t size) {
      double* block = next;
      next += size;
      return block;
    };
    double* qs = take((nn + 1) * nq);
    double* vs = take((nn + 1) * nv);
    const double* inputs = take(nn * 3);
    const double* forces = take(nn);
    const double* dts = take(nn);
    const double* bases = take((nn + 1) * 4);
    double* taus = take(nn * nv);
    double* acc = take(nn * nv);
    double* da_dq = take(nn * nv * nv);
    double* da_dv = take(nn * nv * nv);
    double* da_dtau = take(nn * nv * nv);
    double* pre_q = take(nn * nq);
    double* pre_v = take(nn * nv);
    double* z = take((nn + 1) * kNz);
    double* rot = take((nn + 1) * 9);
    double* a_mat = take(nn * kNz * kNz);
    double* b_mat = take(nn * kNz * kNu);
    double* f_vec = take(nn * kNz);
    double* impact_row = take(nn * 10 * kNz);
    double* impact_v_plus = take(nn * 10);
    double* impact_z = take(nn * 10);
    double* linearize_s = take(1);
    pin::Data& data = r->data;
    double derivative_time = 0.0;  // derivative calls and chart assembly, s
    r->q = Eigen::Map<const Eigen::VectorXd>(qs, nq);
    r->v = Eigen::Map<const Eigen::VectorXd>(vs, nv);
    for (ptrdiff_t k = 0; k < nn; ++k) {
      double* tau_k = taus + k * nv;
      std::fill(tau_k, tau_k + nv, 0.0);
      for (int j = 0; j < 3; ++j) tau_k[r->wheel_v[j]] = inputs[3 * k + j];
      tau_k[r->foot_v] = -r->stiffness * r->q[r->foot_q] - r->damping * r->v[r->foot_v] + forces[k];
      r->tau = Eigen::Map<const Eigen::VectorXd>(tau_k, nv);
      const bool flight = modes[k] == kFlight;
      if (derivatives != 0) {
        const auto tic = Clock::now();
        const ptrdiff_t block = k * nv * nv;
        Eigen::Map<RowMatrix> dq(da_dq + block, nv, nv), dvel(da_dv + block, nv, nv), dtau(da_dtau + block, nv, nv);
        if (flight) {
          pin::computeABADerivatives(r->model, data, r->q, r->v, r->tau);
          // Pinocchio fills the upper triangle of M^-1; the Python binding returns it symmetric
          data.Minv.triangularView<Eigen::StrictlyLower>() = data.Minv.transpose().triangularView<Eigen::StrictlyLower>();
          dtau = data.Minv;
        } else {
          pin::constraintDynamics(r->model, data, r->q, r->v, r->tau, r->contact_models, r->contact_datas, r->prox);
          pin::computeConstraintDynamicsDerivatives(r->model, data, r->contact_models, r->contact_datas, r->prox);
          dtau = data.ddq_dtau;
        }
        dq = data.ddq_dq;
        dvel = data.ddq_dv;
        Eigen::Map<Eigen::VectorXd>(acc + k * nv, nv) = data.ddq;
        derivative_time += std::chrono::duration<double>(Clock::now() - tic).count();
      } else if (flight) {
        pin::aba(r->model, data, r->q, r->v, r->tau);
      } else {
        pin::constraintDynamics(r->model, data, r->q, r->v, r->tau, r->contact_models, r->contact_datas, r->prox);
      }
      const double dt = dts[k];
      Eigen::Map<Eigen::VectorXd> v_next(vs + (k + 1) * nv, nv);
      v_next = data.ddq * dt + r->v;
      r->dv = v_next * dt;
      pin::integrate(r->model, r->q, r->dv, r->q_next);
      // p+ = p + R(q) dv_lin (the body-frame step rotated by the pre-step orientation)
      const Eigen::Quaterniond orientation(r->q[6], r->q[3], r->q[4], r->q[5]);
      r->q_next.head<3>() = r->q.head<3>() + orientation * r->dv.head<3>();
      r->v = v_next;
      if (impacts[k] != 0) {
        r->q_next[r->foot_q] = std::max(r->q_next[r->foot_q], 0.0);
        Eigen::Map<Eigen::VectorXd>(pre_q + k * nq, nq) = r->q_next;
        Eigen::Map<Eigen::VectorXd>(pre_v + k * nv, nv) = r->v;
        const auto tic = Clock::now();
        if (impacts[k] == kTouchdown) {
          pin::impulseDynamics(r->model, data, r->q_next, r->v, r->contact_models, r->contact_datas, 0.0, r->prox);
          if (derivatives == 2) {
            pin::computeImpulseDynamicsDerivatives(r->model, data, r->contact_models, r->contact_datas, 0.0, r->prox);
            r->dvp_dq = data.ddq_dq;
            r->dvp_dv = data.ddq_dv + Eigen::MatrixXd::Identity(nv, nv);  // ddq_dv is d(v+ - v)/dv
          }
          r->v = data.dq_after;
        } else if (impacts[k] == kLiftoff) {
          pin::aba(r->model_zero_gravity, r->data_zero_gravity, r->q_next, r->zeros, r->foot_unit);
          const Eigen::VectorXd y = r->data_zero_gravity.ddq;
          const double alpha = r->v[r->foot_v], s = y[r->foot_v];
          r->v -= y * (alpha / s);
          if (derivatives == 2) {  // dv+/dq = (alpha/s) (y/s dy_l/dq - dy/dq), dv+/dv = I - y e^T / s
            pin::computeABADerivatives(r->model_zero_gravity, r->data_zero_gravity, r->q_next, r->zeros, r->foot_unit);
            const Eigen::MatrixXd& dy_dq = r->data_zero_gravity.ddq_dq;
            r->dvp_dq = alpha * ((y / s) * dy_dq.row(r->foot_v) - dy_dq) / s;
            r->dvp_dv.setIdentity(nv, nv);
            r->dvp_dv.col(r->foot_v) -= y / s;
          }
        }
        if (derivatives == 2) {
          impact_rows(*r, r->dvp_dq, r->dvp_dv, r->v, r->q_next, bases + 4 * k, impact_row + k * 10 * kNz,
                      impact_v_plus + k * 10, impact_z + k * 10);
          derivative_time += std::chrono::duration<double>(Clock::now() - tic).count();
        }
        v_next = r->v;
      }
      r->q = r->q_next;
      Eigen::Map<Eigen::VectorXd>(qs + (k + 1) * nq, nq) = r->q;
    }
    if (derivatives == 2) {
      const auto tic = Clock::now();
      assemble(*r, nn, qs, vs, bases, acc, da_dq, da_dv, da_dtau, z, rot, a_mat, b_mat, f_vec);
      derivative_time += std::chrono::duration<double>(Clock::now() - tic).count();
    }
    if (derivatives != 0) *linearize_s = derivative_time;
    return 0;
  } catch (const std::exception& e) {
    set_error(error, error_size, std::string("archer_rollout_run: ") + e.what());
    return -1;
  }
}

}  // extern "C"
