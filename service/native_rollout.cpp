// The MPC's hybrid rollout in C++ (service/native.py loads it with ctypes).
//
// One call runs service.mpc.Mpc.rollout's loop: per node k, the generalized force's foot
// entry tau_l = -k l - b l' + f_k (the wheel torques are already in taus[k]), the
// acceleration (flight: ABA; ground: constrained dynamics, foot pinned), optionally its
// analytic derivatives (the next linearization's Pinocchio pass), the semi-implicit
// Lie-Euler step
//     v+ = v + a dt,   q+ = integrate(q, v+ dt),   p+ = p + R(q) v+_lin dt,
// and at a scheduled impact the hard stop l = max(l, 0), the pre-impact state, and the
// impact map (touchdown: impulse dynamics, zero restitution; lift-off:
// v+ = v - y l' / y_l with y = M^-1 e from the gravity-free ABA at v = 0, tau = e).
// The Python loop does the same operations with the same Pinocchio functions; the tests
// hold the two equal knot by knot.
//
// All arrays live in one C-contiguous buffer per rollout (numpy's row-major; layout below).
#include <pinocchio/algorithm/aba-derivatives.hpp>
#include <pinocchio/algorithm/aba.hpp>
#include <pinocchio/algorithm/constrained-dynamics-derivatives.hpp>
#include <pinocchio/algorithm/constrained-dynamics.hpp>
#include <pinocchio/algorithm/impulse-dynamics.hpp>
#include <pinocchio/algorithm/joint-configuration.hpp>
#include <pinocchio/multibody.hpp>
#include <pinocchio/serialization.hpp>

#include <algorithm>
#include <chrono>
#include <cstdint>
#include <cstdio>
#include <exception>
#include <string>

namespace pin = pinocchio;

namespace {

using RowMatrix = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using Clock = std::chrono::steady_clock;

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
  int32_t wheel_v[3] = {0, 0, 0};
  double stiffness = 0.0;  // k, N/m
  double damping = 0.0;    // b, N s/m
  // scratch vectors of the explicitly instantiated argument type (no per-step allocation)
  Eigen::VectorXd q, v, tau, dv, q_next, zeros, foot_unit;
};

void set_error(char* error, int error_size, const std::string& message) {
  if (error != nullptr && error_size > 0) std::snprintf(error, static_cast<size_t>(error_size), "%s", message.c_str());
}

}  // namespace

extern "C" {

// Version of this C interface; service/native.py refuses a library of another version.
int archer_native_abi(void) { return 2; }

// A rollout kernel for the model serialized by pinocchio.Model.saveToString(), with the
// foot's 3D point contact at `contact_placement` (12 values: the rotation row-major, then
// the translation, m) in the frame of joint `foot_joint_id`, expressed
// LOCAL_WORLD_ALIGNED; the foot entries foot_q, foot_v, the wheels' velocity entries wheel_v (3);
// spring k (N/m) and damper b (N s/m).
// Returns nullptr and a message in `error` on failure.
void* archer_rollout_new(const char* model_text, int foot_joint_id, const double* contact_placement, int foot_q,
                         int foot_v, const int32_t* wheel_v, double stiffness, double damping, char* error,
                         int error_size) {
  try {
    auto* r = new Rollout;
    pin::serialization::loadFromString(r->model, std::string(model_text));
    if (foot_joint_id <= 0 || foot_joint_id >= static_cast<int>(r->model.njoints) || foot_q < 0 ||
        foot_q >= r->model.nq || foot_v < 0 || foot_v >= r->model.nv ||
        std::any_of(wheel_v, wheel_v + 3, [&](int32_t j) { return j < 0 || j >= r->model.nv; })) {
      delete r;
      set_error(error, error_size, "archer_rollout_new: foot joint or foot indices out of the model's range");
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
    std::copy(wheel_v, wheel_v + 3, r->wheel_v);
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
//   qs (n+1, nq) with q0 in row 0 | vs (n+1, nv) with v0 in row 0 | inputs (n, 3) wheel torques (N m)
//   | forces (n) cable forces (N) | dts (n) s | taus (n, nv) | acc (n, nv) | da_dq, da_dv, da_dtau
//   (n, nv, nv) each | pre_q (n, nq) | pre_v (n, nv) | derivatives_s (1)
// One hybrid rollout of n nodes (see the file comment) in `buffer`. modes[k]: 0 flight,
// 1 ground; impacts[k]: 0 none, 1 touchdown, 2 lift-off at the end of step k. With
// `derivatives` != 0, acc and the da_* stacks receive v' and its derivatives at knots
// 0..n-1 (Pinocchio's tangent and column order; in stance those of the constrained
// dynamics) and derivatives_s their wall time (s); otherwise they are left untouched.
// pre_q/pre_v rows are written at impact steps only. Returns 0, or -1 with a message in
// `error` (a Pinocchio exception).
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
    double* taus = take(nn * nv);
    double* acc = take(nn * nv);
    double* da_dq = take(nn * nv * nv);
    double* da_dv = take(nn * nv * nv);
    double* da_dtau = take(nn * nv * nv);
    double* pre_q = take(nn * nq);
    double* pre_v = take(nn * nv);
    double* derivatives_s = take(1);
    pin::Data& data = r->data;
    double derivative_time = 0.0;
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
        if (impacts[k] == kTouchdown) {
          pin::impulseDynamics(r->model, data, r->q_next, r->v, r->contact_models, r->contact_datas, 0.0, r->prox);
          r->v = data.dq_after;
        } else if (impacts[k] == kLiftoff) {
          pin::aba(r->model_zero_gravity, r->data_zero_gravity, r->q_next, r->zeros, r->foot_unit);
          const Eigen::VectorXd& y = r->data_zero_gravity.ddq;
          r->v -= y * (r->v[r->foot_v] / y[r->foot_v]);
        }
        v_next = r->v;
      }
      r->q = r->q_next;
      Eigen::Map<Eigen::VectorXd>(qs + (k + 1) * nq, nq) = r->q;
    }
    *derivatives_s = derivative_time;
    return 0;
  } catch (const std::exception& e) {
    set_error(error, error_size, std::string("archer_rollout_run: ") + e.what());
    return -1;
  }
}

}  // extern "C"
