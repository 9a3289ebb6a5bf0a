"""C++ source of the ``fast_impl: cpp`` update (built by :mod:`common.sac.native`).

The same computation as :func:`common.sac.scripted.sac_steps`, registered as the custom op
``torch.ops.arl_sac.sac_steps``. Two paths: the generic one is that function line for line as ATen calls
from C++ (any device ATen supports: CUDA included, unmeasured); on the CPU (float32, contiguous
parameters) a whole step runs on raw pointers, with no ATen op inside it: the matrix products call the
BLAS ``sgemm_`` that torch links (MKL in the PyPI wheels; weakly linked: where there is none, the generic
path runs), the element-wise work between them runs as a few fused loops (the actor head, the losses'
gradients, bias + ReLU, ReLU backward + bias gradient, Adam + polyak), with the same formulas, and every
intermediate lives in a per-thread workspace reused from call to call. Tests run both paths on the CPU
(``SACAgent._native_generic``). Kept as a Python string so that it ships with the package like any module.
"""

SOURCE = r"""
#include <ATen/ATen.h>
#include <torch/library.h>

#include <algorithm>
#if defined(__SSE__)
#include <xmmintrin.h>
#endif
#include <cmath>
#include <vector>

using at::Tensor;
using TensorList = std::vector<Tensor>;

namespace {

// The MLP on x: returns every layer's input (x, the post-ReLU activations) and the output last.
TensorList forward(const Tensor& x0, const Tensor* ws, const Tensor* bs, int64_t layers, bool stacked) {
  TensorList acts;
  acts.reserve(layers + 1);
  acts.push_back(x0);
  Tensor x = x0;
  for (int64_t j = 0; j < layers; ++j) {
    Tensor y = stacked ? at::baddbmm(bs[j], x, ws[j]) : at::addmm(bs[j], x, ws[j]);
    if (j + 1 < layers) y.relu_();
    acts.push_back(y);
    x = y;
  }
  return acts;
}

// Vector-Jacobian product of forward for dL/d out = g (the first g.size(-2) rows); parameter gradients
// from the first `rows` rows into gws / gbs; returns dL/dz0. wts: transposed weights.
Tensor backward(const TensorList& acts, Tensor g, const Tensor* wts, const Tensor* gws, const Tensor* gbs,
                int64_t layers, int64_t rows, bool stacked) {
  const int64_t m = g.size(-2);
  for (int64_t j = layers - 1; j >= 0; --j) {
    Tensor x = acts[j];
    if (x.size(-2) != m) x = x.narrow(-2, 0, m);
    Tensor gk = rows != m ? g.narrow(-2, 0, rows) : g;
    Tensor xk = rows != m ? x.narrow(-2, 0, rows) : x;
    if (stacked) {
      at::bmm_out(const_cast<Tensor&>(gws[j]), xk.transpose(1, 2), gk);
      at::sum_out(const_cast<Tensor&>(gbs[j]), gk, {1}, true);
    } else {
      at::mm_out(const_cast<Tensor&>(gws[j]), xk.t(), gk);
      at::sum_out(const_cast<Tensor&>(gbs[j]), gk, {0}, false);
    }
    if (j > 0) {  // through the layer (g W^T), then through the ReLU that produced x
      // an outer product: a broadcast multiply is many times faster than (b)mm
      Tensor through = g.size(-1) == 1 ? g * wts[j] : stacked ? at::bmm(g, wts[j]) : at::mm(g, wts[j]);
      g = at::threshold_backward(through, x, 0.0);
    }
  }
  return g;
}

// One Adam step of every parameter (torch.optim.Adam's formulas), then polyak.
void adam_and_polyak(Tensor& steps, bool fused_adam, const TensorList& adam_p, const TensorList& adam_g,
                     const TensorList& adam_m, const TensorList& adam_v, const TensorList& adam_s, Tensor& flat_param,
                     const Tensor& flat_grad, Tensor& exp_avg, Tensor& exp_avg_sq, const Tensor& flat_qf,
                     Tensor& flat_target, double lr, double beta1, double beta2, double eps, double tau) {
  steps.add_(1.0);
  if (fused_adam) {
    at::_fused_adam_(adam_p, adam_g, adam_m, adam_v, {}, adam_s, lr, beta1, beta2, 0.0, eps, false, false);
  } else {
    Tensor step = steps.select(0, 0);
    Tensor step_size = at::pow(beta1, step).sub_(1.0).reciprocal_().mul_(lr);
    Tensor bias2_sqrt = at::pow(beta2, step).neg_().add_(1.0).sqrt_();
    exp_avg.lerp_(flat_grad, 1.0 - beta1);
    exp_avg_sq.mul_(beta2).addcmul_(flat_grad, flat_grad, 1.0 - beta2);
    Tensor denom = exp_avg_sq.sqrt().div_(bias2_sqrt).add_(eps).div_(step_size);
    flat_param.addcdiv_(exp_avg, denom);
  }
  flat_target.lerp_(flat_qf, tau);
}

// Flush-to-zero and denormals-are-zero for the scope of this object (x86 SSE control register).
struct FlushSubnormals {
#if defined(__SSE__)
  unsigned int saved = _mm_getcsr();
  FlushSubnormals() { _mm_setcsr(saved | 0x8040); }
  ~FlushSubnormals() { _mm_setcsr(saved); }
#endif
};

// ---- The CPU path (float32): the whole step on raw pointers. The matrix products call the BLAS that
// torch links (sgemm_, MKL here) directly; everything between them runs as fused loops; every buffer lives
// in a per-thread workspace reused across calls. No ATen op runs inside a step: at these sizes their
// dispatch, allocation and set-up cost more than their arithmetic. Same formulas, in the same order, as
// the generic path below. Without a BLAS sgemm_ (weak symbol: null) the generic path runs instead.

extern "C" void sgemm_(const char* transa, const char* transb, const int* m, const int* n, const int* k,
                       const float* alpha, const float* a, const int* lda, const float* b, const int* ldb,
                       const float* beta, float* c, const int* ldc) __attribute__((weak));

// Row-major C (m x n) = op(A) op(B) + beta C; op(X) = X^T where tx. lda, ldb, ldc: row strides.
void gemm(bool ta, bool tb, int64_t m, int64_t n, int64_t k, const float* a, int64_t lda, const float* b,
          int64_t ldb, float beta, float* c, int64_t ldc) {
  const char ca = ta ? 'T' : 'N', cb = tb ? 'T' : 'N';
  const int im = static_cast<int>(m), in = static_cast<int>(n), ik = static_cast<int>(k);
  const int ia = static_cast<int>(lda), ib = static_cast<int>(ldb), ic = static_cast<int>(ldc);
  const float one = 1.0f;
  sgemm_(&cb, &ca, &in, &im, &ik, &one, b, &ib, a, &ia, &beta, c, &ic);  // column-major: C^T = op(B)^T op(A)^T
}

// Per-thread scratch memory, grown on demand and kept: carved into 64-byte aligned buffers each call.
struct Arena {
  std::vector<float> data;
  size_t used = 0;
  std::vector<std::pair<float**, size_t>> wanted;
  void want(float** p, size_t floats) { wanted.emplace_back(p, (floats + 15) / 16 * 16); }
  void carve() {
    size_t total = 16;
    for (auto& w : wanted) total += w.second;
    if (data.size() < total) data.assign(total, 0.0f);
    float* base = data.data();
    base += (16 - (reinterpret_cast<uintptr_t>(base) / sizeof(float)) % 16) % 16;
    for (auto& w : wanted) { *w.first = base; base += w.second; }
    wanted.clear();
  }
};

// One MLP (nc stacked copies: the critics) as pointers: layer j maps dim[j] -> dim[j + 1], copy c's weights
// at w[j] + c dim[j] dim[j + 1], its biases at b[j] + c dim[j + 1].
struct Mlp {
  int64_t layers = 0, nc = 1;
  std::vector<int64_t> dim;
  std::vector<float*> w, b;
  Mlp(const Tensor* ws, const Tensor* bs, int64_t n_layers, bool stacked) : layers(n_layers) {
    nc = stacked ? ws[0].size(0) : 1;
    dim.push_back(ws[0].size(-2));
    for (int64_t j = 0; j < layers; ++j) {
      dim.push_back(ws[j].size(-1));
      w.push_back(ws[j].data_ptr<float>());
      b.push_back(bs[j].data_ptr<float>());
    }
  }
  int64_t widest() const { return *std::max_element(dim.begin() + 1, dim.end()); }
};

// Whether tensors are CPU float32 and contiguous (what the CPU path reads by pointer).
bool cpu_float_contiguous(const Tensor* ts, int64_t count) {
  for (int64_t i = 0; i < count; ++i) {
    if (!ts[i].device().is_cpu() || ts[i].scalar_type() != at::kFloat || !ts[i].is_contiguous()) return false;
  }
  return true;
}

// Forward over `rows` rows of x (row stride ldx; copy c reads x + c x_copy_stride): acts[j + 1] (nc, rows,
// dim[j + 1]) gets layer j's output, bias added and ReLU'd (not the last layer's) in one pass after the product.
void mlp_forward(const Mlp& net, const float* x, int64_t ldx, int64_t x_copy_stride, int64_t rows,
                 float* const* acts) {
  for (int64_t c = 0; c < net.nc; ++c) {
    for (int64_t j = 0; j < net.layers; ++j) {
      const int64_t din = net.dim[j], dout = net.dim[j + 1];
      const float* in = j == 0 ? x + c * x_copy_stride : acts[j] + c * rows * din;
      const int64_t ld = j == 0 ? ldx : din;
      float* __restrict__ y = acts[j + 1] + c * rows * dout;
      const float* __restrict__ bias = net.b[j] + c * dout;
      gemm(false, false, rows, dout, din, in, ld, net.w[j] + c * din * dout, dout, 0.0f, y, dout);
      if (j + 1 < net.layers) {
        for (int64_t r = 0; r < rows; ++r) {
          float* __restrict__ row = y + r * dout;
          for (int64_t i = 0; i < dout; ++i) row[i] = std::max(row[i] + bias[i], 0.0f);
        }
      } else {
        for (int64_t r = 0; r < rows; ++r) {
          float* __restrict__ row = y + r * dout;
          for (int64_t i = 0; i < dout; ++i) row[i] += bias[i];
        }
      }
    }
  }
}

// Column sums of the first `rows` rows of g (rows x h) into out (h), in double as before.
void colsum(const float* g, int64_t rows, int64_t h, float* out, double* sums) {
  std::fill(sums, sums + h, 0.0);
  for (int64_t r = 0; r < rows; ++r) {
    const float* __restrict__ row = g + r * h;
    for (int64_t i = 0; i < h; ++i) sums[i] += row[i];
  }
  for (int64_t i = 0; i < h; ++i) out[i] = static_cast<float>(sums[i]);
}

// Vector-Jacobian product of mlp_forward for dL/d out = g (nc, m, dim[L]) on the first m of the forward's
// fwd_rows rows: parameter gradients from the first `rows` rows into gw / gb (Mlp-shaped: gw[j] + c ...),
// each layer's ReLU backward and the next bias gradient (summed in double) in one pass. Returns dL/dz0
// (nc, m, dim[1]): in buf_a or buf_b (each nc m widest floats), or g itself for one layer.
float* mlp_backward(const Mlp& net, const Mlp& grad, const float* x, int64_t ldx, int64_t x_copy_stride,
                    float* const* acts, int64_t fwd_rows, float* g, int64_t m, int64_t rows, float* buf_a,
                    float* buf_b, double* sums) {
  float* bufs[2] = {buf_a, buf_b};
  int which = 0;
  for (int64_t j = net.layers - 1; j >= 0; --j) {
    const int64_t din = net.dim[j], dout = net.dim[j + 1];
    float* through = bufs[which];
    for (int64_t c = 0; c < net.nc; ++c) {
      const float* xc = j == 0 ? x + c * x_copy_stride : acts[j] + c * fwd_rows * din;
      const int64_t ld = j == 0 ? ldx : din;
      const float* gc = g + c * m * dout;
      const float* wc = net.w[j] + c * din * dout;
      gemm(true, false, din, dout, rows, xc, ld, gc, dout, 0.0f, grad.w[j] + c * din * dout, dout);
      if (j == net.layers - 1) colsum(gc, rows, dout, grad.b[j] + c * dout, sums);
      if (j == 0) continue;
      std::fill(sums, sums + din, 0.0);
      // through the layer (g W^T), then through the ReLU that produced x, summing the bias gradient below
      float* tc = through + c * m * din;
      if (dout == 1) {  // an outer product
        for (int64_t r = 0; r < m; ++r) {
          const float gr = gc[r];
          const float* __restrict__ xr = xc + r * ld;
          float* __restrict__ tr = tc + r * din;
          for (int64_t i = 0; i < din; ++i) tr[i] = xr[i] > 0.0f ? gr * wc[i] : 0.0f;
          if (r < rows) {
            for (int64_t i = 0; i < din; ++i) sums[i] += tr[i];
          }
        }
      } else {
        gemm(false, true, m, din, dout, gc, dout, wc, dout, 0.0f, tc, din);
        for (int64_t r = 0; r < m; ++r) {
          const float* __restrict__ xr = xc + r * ld;
          float* __restrict__ tr = tc + r * din;
          for (int64_t i = 0; i < din; ++i) tr[i] = xr[i] > 0.0f ? tr[i] : 0.0f;
          if (r < rows) {
            for (int64_t i = 0; i < din; ++i) sums[i] += tr[i];
          }
        }
      }
      for (int64_t i = 0; i < din; ++i) grad.b[j - 1][c * din + i] = static_cast<float>(sums[i]);
    }
    if (j > 0) {
      g = through;
      which ^= 1;
    }
  }
  return g;
}

struct LossSums {
  double td2 = 0, q = 0, min_q_pi = 0, value2 = 0, log_prob = 0;
};

// One Adam step (torch.optim.Adam's formulas) over the flat buffers, then polyak (state: sac_steps').
// Out of line: inlined into cpu_steps, gcc no longer vectorises these loops.
__attribute__((noinline)) void adam_and_polyak_raw(at::TensorList state, double lr, double beta1, double beta2,
                                                   double eps, double tau) {
  float* __restrict__ p = state[2].data_ptr<float>();
  const float* __restrict__ g = state[3].data_ptr<float>();
  float* __restrict__ m = state[4].data_ptr<float>();
  float* __restrict__ v = state[5].data_ptr<float>();
  float* __restrict__ steps = state[6].data_ptr<float>();
  const float* __restrict__ src = state[7].data_ptr<float>();
  float* __restrict__ dst = state[8].data_ptr<float>();
  const int64_t size = state[2].numel(), n_steps = state[6].numel(), target_size = state[8].numel();
  for (int64_t i = 0; i < n_steps; ++i) steps[i] += 1.0f;
  const double t = steps[0];
  const float step_size = static_cast<float>(lr / (1.0 - std::pow(beta1, t)));
  const float bias2_sqrt = static_cast<float>(std::sqrt(1.0 - std::pow(beta2, t)));
  const float w1 = static_cast<float>(1.0 - beta1), b2 = static_cast<float>(beta2);
  const float w2 = static_cast<float>(1.0 - beta2), e = static_cast<float>(eps);
  // Moments of parameters whose gradient stays 0 (a dead ReLU unit) decay into subnormal floats, on which
  // x86 arithmetic is ~100x slower; flush them to zero here (their effect on a parameter is below 1e-30).
  const FlushSubnormals flush;
  for (int64_t i = 0; i < size; ++i) {
    const float mi = m[i] + w1 * (g[i] - m[i]);  // lerp(m, g, 1 - beta1)
    const float vi = v[i] * b2 + w2 * g[i] * g[i];
    m[i] = mi;
    v[i] = vi;
    p[i] -= step_size * mi / (std::sqrt(vi) / bias2_sqrt + e);
  }
  const float tw = static_cast<float>(tau);
  for (int64_t i = 0; i < target_size; ++i) dst[i] += tw * (src[i] - dst[i]);  // lerp(target, qf, tau)
}

struct CpuArgs {
  const Tensor *actor_w, *actor_b, *qf_w, *qf_b, *target_w, *target_b, *vf_w, *vf_b;
  const Tensor *actor_gw, *actor_gb, *qf_gw, *qf_gb, *vf_gw, *vf_gb;
  int64_t la, lq, lv;
};

// The CPU path of sac_steps (same arguments); returns an undefined tensor where it does not apply.
Tensor cpu_steps(const CpuArgs& a, at::TensorList state, at::TensorList batch, int64_t k, double gamma,
                 bool bound_target, double target_lo, double target_hi, double tau, double lr, double beta1,
                 double beta2, double eps, double target_entropy, double log_std_min, double log_std_max,
                 bool autotune) {
  const Tensor &obs = batch[0], &actions = batch[1], &rewards = batch[2], &next_obs = batch[3];
  const Tensor &terminated = batch[4], &noise = batch[5];
  if (sgemm_ == nullptr) return {};
  for (const Tensor& t : batch) {
    if (!t.device().is_cpu() || t.scalar_type() != at::kFloat) return {};
  }
  if (!noise.is_contiguous() || obs.stride(1) != 1 || next_obs.stride(1) != 1 || actions.stride(1) != 1) return {};
  if (!cpu_float_contiguous(&state[0], 9)) return {};
  using Group = std::pair<const Tensor*, int64_t>;
  const std::initializer_list<Group> groups{
      {a.actor_w, a.la}, {a.actor_b, a.la}, {a.qf_w, a.lq},     {a.qf_b, a.lq},     {a.target_w, a.lq},
      {a.target_b, a.lq}, {a.vf_w, a.lv},   {a.vf_b, a.lv},     {a.actor_gw, a.la}, {a.actor_gb, a.la},
      {a.qf_gw, a.lq},    {a.qf_gb, a.lq},  {a.vf_gw, a.lv},    {a.vf_gb, a.lv}};
  for (auto [ts, count] : groups) {
    if (!cpu_float_contiguous(ts, count)) return {};
  }
  if (a.qf_w[a.lq - 1].size(-1) != 1 || a.vf_w[a.lv - 1].size(-1) != 1) return {};

  const Mlp actor(a.actor_w, a.actor_b, a.la, false), qf(a.qf_w, a.qf_b, a.lq, true);
  const Mlp target(a.target_w, a.target_b, a.lq, true), vf(a.vf_w, a.vf_b, a.lv, false);
  const Mlp actor_g(a.actor_gw, a.actor_gb, a.la, false), qf_g(a.qf_gw, a.qf_gb, a.lq, true);
  const Mlp vf_g(a.vf_gw, a.vf_gb, a.lv, false);
  const int64_t n = obs.size(0) / k, obs_dim = obs.size(1), act_dim = actions.size(1), dim = obs_dim + act_dim;
  const int64_t nc = qf.nc, a2 = 2 * act_dim;

  thread_local Arena arena;
  float *actor_in, *critic_in, *target_in, *action, *scaled_noise, *mask, *log_prob, *grad_q, *grad_v;
  float *grad_actor_out, *grad_pi, *buf_a, *buf_b;
  std::vector<float*> a_acts(actor.layers + 1), q_acts(qf.layers + 1), t_acts(target.layers + 1),
      v_acts(vf.layers + 1);
  arena.want(&actor_in, 2 * n * obs_dim);
  arena.want(&critic_in, 2 * n * dim);
  arena.want(&target_in, n * dim);
  for (int64_t j = 1; j <= actor.layers; ++j) arena.want(&a_acts[j], 2 * n * actor.dim[j]);
  for (int64_t j = 1; j <= qf.layers; ++j) arena.want(&q_acts[j], nc * 2 * n * qf.dim[j]);
  for (int64_t j = 1; j <= target.layers; ++j) arena.want(&t_acts[j], nc * n * target.dim[j]);
  for (int64_t j = 1; j <= vf.layers; ++j) arena.want(&v_acts[j], n * vf.dim[j]);
  for (float** p : {&action, &scaled_noise, &mask}) arena.want(p, 2 * n * act_dim);
  arena.want(&log_prob, 2 * n);
  arena.want(&grad_q, nc * 2 * n);
  arena.want(&grad_v, n);
  arena.want(&grad_actor_out, n * a2);
  arena.want(&grad_pi, n * act_dim);
  const int64_t widest = std::max({actor.widest(), qf.widest(), vf.widest()});
  arena.want(&buf_a, nc * 2 * n * widest);
  arena.want(&buf_b, nc * 2 * n * widest);
  arena.carve();
  std::vector<double> sums_buf(widest);
  double* sums = sums_buf.data();

  const float* log_alpha = state[0].data_ptr<float>();
  float* alpha_grad = state[1].data_ptr<float>();
  const float* obs_p = obs.data_ptr<float>();
  const float* next_p = next_obs.data_ptr<float>();
  const float* act_p = actions.data_ptr<float>();
  const float* rew_p = rewards.data_ptr<float>();
  const float* term_p = terminated.data_ptr<float>();
  const float* noise_p = noise.data_ptr<float>();
  const int64_t obs_ld = obs.stride(0), next_ld = next_obs.stride(0), act_ld = actions.stride(0);
  const int64_t rew_s = rewards.stride(0), term_s = terminated.stride(0);
  const float lmin = static_cast<float>(log_std_min), lmax = static_cast<float>(log_std_max);
  const float lp_offset = static_cast<float>(act_dim * (0.9189385332046727 + 2.0 * 0.6931471805599453));
  const float td_scale = static_cast<float>(2.0 / static_cast<double>(nc * n));
  const float min_grad = static_cast<float>(-1.0 / static_cast<double>(n));
  const float v_scale = static_cast<float>(2.0 / static_cast<double>(n));
  const float gamma_f = static_cast<float>(gamma);
  const float lo_f = static_cast<float>(target_lo), hi_f = static_cast<float>(target_hi);
  Tensor metrics;
  for (int64_t i = 0; i < k; ++i) {
    const float log_alpha_f = *log_alpha, alpha = std::exp(log_alpha_f);
    const int64_t row0 = i * n;
    // Inputs: actor [s; s'], critics [(s, a); (s, pi(s))] (actions filled by the head), target (s', a').
    for (int64_t r = 0; r < n; ++r) {
      const float* o = obs_p + (row0 + r) * obs_ld;
      const float* o2 = next_p + (row0 + r) * next_ld;
      const float* ac = act_p + (row0 + r) * act_ld;
      std::copy(o, o + obs_dim, actor_in + r * obs_dim);
      std::copy(o2, o2 + obs_dim, actor_in + (n + r) * obs_dim);
      std::copy(o, o + obs_dim, critic_in + r * dim);
      std::copy(ac, ac + act_dim, critic_in + r * dim + obs_dim);
      std::copy(o, o + obs_dim, critic_in + (n + r) * dim);
      std::copy(o2, o2 + obs_dim, target_in + r * dim);
    }
    mlp_forward(actor, actor_in, obs_dim, 0, 2 * n, a_acts.data());
    // Actor head: [mean, raw_log_std] -> action, std * noise, the clip's mask, log pi.
    {
      const float* out = a_acts[actor.layers];
      const float* z = noise_p + i * 2 * n * act_dim;
      for (int64_t r = 0; r < 2 * n; ++r) {
        float half = 0.0f, z2 = 0.0f;
        for (int64_t j = 0; j < act_dim; ++j) {
          const float mean = out[r * a2 + j], raw = out[r * a2 + act_dim + j], zj = z[r * act_dim + j];
          const float ls = std::min(std::max(raw, lmin), lmax);
          const float scaled = std::exp(ls) * zj;
          const float u = mean + scaled;
          const float act = std::tanh(u);
          const float x = u * -2.0f;
          const float softplus = x > 20.0f ? x : std::log1p(std::exp(x));
          half += (u + softplus) - 0.5f * ls;
          z2 += zj * zj;
          action[r * act_dim + j] = act;
          scaled_noise[r * act_dim + j] = scaled;
          mask[r * act_dim + j] = raw == ls ? 1.0f : 0.0f;
          if (r >= n) target_in[(r - n) * dim + obs_dim + j] = act;  // (s', a')
          else critic_in[(n + r) * dim + obs_dim + j] = act;         // (s, pi(s))
        }
        log_prob[r] = (z2 * -0.5f - lp_offset) + 2.0f * half;
      }
    }
    mlp_forward(target, target_in, dim, 0, n, t_acts.data());
    mlp_forward(qf, critic_in, dim, 0, 2 * n, q_acts.data());
    mlp_forward(vf, actor_in, obs_dim, 0, n, v_acts.data());
    // Losses' gradients: dL/dq for both critic passes, dL/dV; the sums the metrics need.
    LossSums s;
    {
      const float* q = q_acts[qf.layers];
      const float* t_out = t_acts[target.layers];
      const float* v = v_acts[vf.layers];
      for (int64_t r = 0; r < n; ++r) {
        float next_q = t_out[r];
        for (int64_t c = 1; c < nc; ++c) next_q = std::min(next_q, t_out[c * n + r]);
        const float next_v = next_q + -1.0f * alpha * log_prob[n + r];
        const float discount = (1.0f - term_p[(row0 + r) * term_s]) * gamma_f;
        float tgt = rew_p[(row0 + r) * rew_s] + discount * next_v;
        if (bound_target) tgt = std::min(std::max(tgt, lo_f), hi_f);  // clamp(y, lo, hi) as at::clamp
        for (int64_t c = 0; c < nc; ++c) {
          const float qc = q[c * 2 * n + r], td = qc - tgt;
          grad_q[c * 2 * n + r] = td * td_scale;
          s.td2 += static_cast<double>(td) * td;
          s.q += qc;
        }
        int64_t argmin = 0;
        float min_q = q[n + r];
        for (int64_t c = 1; c < nc; ++c) {
          if (q[c * 2 * n + n + r] < min_q) { min_q = q[c * 2 * n + n + r]; argmin = c; }
        }
        for (int64_t c = 0; c < nc; ++c) grad_q[c * 2 * n + n + r] = c == argmin ? min_grad : 0.0f;
        const float value_error = v[r] - (min_q + -1.0f * alpha * log_prob[r]);
        grad_v[r] = value_error * v_scale;
        s.min_q_pi += min_q;
        s.value2 += static_cast<double>(value_error) * value_error;
        s.log_prob += log_prob[r];
      }
    }
    // Backward: critics (both passes), then dL/d pi through the critics' first layer, actor, value net.
    const float* grad_z0 = mlp_backward(qf, qf_g, critic_in, dim, 0, q_acts.data(), 2 * n, grad_q, 2 * n, n,
                                        buf_a, buf_b, sums);
    {
      const int64_t h = qf.dim[1];
      std::fill(grad_pi, grad_pi + n * act_dim, 0.0f);
      for (int64_t c = 0; c < nc; ++c) {
        const float* w0 = qf.w[0] + c * dim * h + obs_dim * h;  // rows of W0 for the action inputs
        const float* gz = grad_z0 + c * 2 * n * h + n * h;
        gemm(false, true, n, act_dim, h, gz, h, w0, h, 1.0f, grad_pi, act_dim);
      }
    }
    {
      const float g_lp = alpha / static_cast<float>(n);
      for (int64_t r = 0; r < n; ++r) {
        for (int64_t j = 0; j < act_dim; ++j) {
          const int64_t e = r * act_dim + j;
          const float act = action[e], g = grad_pi[e];
          const float g_u = g - act * (act * g - 2.0f * g_lp);
          grad_actor_out[r * a2 + j] = g_u;
          grad_actor_out[r * a2 + act_dim + j] = (g_u * scaled_noise[e] - g_lp) * mask[e];
        }
      }
    }
    // the actor's and value net's first layer is fed the first n rows of actor_in (s)
    mlp_backward(actor, actor_g, actor_in, obs_dim, 0, a_acts.data(), 2 * n, grad_actor_out, n, n, buf_a, buf_b,
                 sums);
    mlp_backward(vf, vf_g, actor_in, obs_dim, 0, v_acts.data(), n, grad_v, n, n, buf_a, buf_b, sums);
    const float log_prob_mean = static_cast<float>(s.log_prob / static_cast<double>(n));
    const float alpha_coef = -(log_prob_mean + static_cast<float>(target_entropy));
    if (autotune) *alpha_grad = alpha_coef;
    if (i == k - 1) {
      const double nq = static_cast<double>(nc * n);
      metrics = at::empty({7}, obs.options());
      float* mt = metrics.data_ptr<float>();
      mt[0] = static_cast<float>(s.td2 / nq);
      mt[1] = alpha * log_prob_mean - static_cast<float>(s.min_q_pi / static_cast<double>(n));
      mt[2] = autotune ? log_alpha_f * alpha_coef : 0.0f;
      mt[3] = static_cast<float>(s.value2 / static_cast<double>(n));
      mt[4] = alpha;
      mt[5] = static_cast<float>(s.q / nq);
      mt[6] = -log_prob_mean;
    }
    adam_and_polyak_raw(state, lr, beta1, beta2, eps, tau);
  }
  return metrics;
}

// nets: for each of actor, qf, target, vf: weights, biases (and transposed weights, not for target);
// grads: actor, qf, vf: weights then biases; state: log_alpha, alpha_grad, flat_param, flat_grad,
// exp_avg, exp_avg_sq, steps, flat_qf, flat_target; batch: obs, actions, rewards, next_obs, terminated,
// noise.
Tensor sac_steps(at::TensorList nets, int64_t actor_layers, int64_t qf_layers, int64_t vf_layers,
                 at::TensorList grads, at::TensorList state, at::TensorList batch, int64_t n_updates,
                 double gamma, bool bound_target, double target_lo, double target_hi, double tau, double lr,
                 double beta1, double beta2, double eps, double target_entropy, double log_std_min,
                 double log_std_max, bool autotune, bool fused_adam, bool generic) {
  const int64_t la = actor_layers, lq = qf_layers, lv = vf_layers;
  const Tensor* actor_w = &nets[0];
  const Tensor* actor_b = actor_w + la;
  const Tensor* actor_wt = actor_b + la;
  const Tensor* qf_w = actor_wt + la;
  const Tensor* qf_b = qf_w + lq;
  const Tensor* qf_wt = qf_b + lq;
  const Tensor* target_w = qf_wt + lq;
  const Tensor* target_b = target_w + lq;
  const Tensor* vf_w = target_b + lq;
  const Tensor* vf_b = vf_w + lv;
  const Tensor* vf_wt = vf_b + lv;
  const Tensor* actor_gw = &grads[0];
  const Tensor* actor_gb = actor_gw + la;
  const Tensor* qf_gw = actor_gb + la;
  const Tensor* qf_gb = qf_gw + lq;
  const Tensor* vf_gw = qf_gb + lq;
  const Tensor* vf_gb = vf_gw + lv;
  Tensor log_alpha = state[0], alpha_grad = state[1], flat_param = state[2], flat_grad = state[3];
  Tensor exp_avg = state[4], exp_avg_sq = state[5], steps = state[6], flat_qf = state[7], flat_target = state[8];
  if (!generic) {  // the CPU path where it applies
    const CpuArgs args{actor_w, actor_b, qf_w, qf_b, target_w, target_b, vf_w, vf_b,
                       actor_gw, actor_gb, qf_gw, qf_gb, vf_gw, vf_gb, la, lq, lv};
    Tensor out = cpu_steps(args, state, batch, n_updates, gamma, bound_target, target_lo, target_hi, tau, lr,
                           beta1, beta2, eps, target_entropy, log_std_min, log_std_max, autotune);
    if (out.defined()) return out;
  }
  const Tensor &obs = batch[0], &actions = batch[1], &rewards = batch[2], &next_obs = batch[3];
  const Tensor &terminated = batch[4], &noise = batch[5];

  const int64_t k = n_updates, n = obs.size(0) / n_updates;
  const int64_t obs_dim = obs.size(1), act_dim = actions.size(1), dim = obs_dim + act_dim;
  const int64_t n_critics = qf_w[0].size(0);
  const auto opts = obs.options();
  using at::indexing::Slice;
  Tensor obs_k = obs.reshape({k, n, obs_dim});
  Tensor next_k = next_obs.reshape({k, n, obs_dim});
  // Work that does not depend on the parameters, once for all steps.
  Tensor actor_in = at::cat({obs_k, next_k}, 1);
  Tensor critic_in = at::empty({k, 2 * n, dim}, opts);
  critic_in.view({k, 2, n, dim}).narrow(3, 0, obs_dim).copy_(obs_k.unsqueeze(1));
  critic_in.narrow(1, 0, n).narrow(2, obs_dim, act_dim).copy_(actions.reshape({k, n, act_dim}));
  Tensor target_in = at::empty({k, n, dim}, opts);
  target_in.narrow(2, 0, obs_dim).copy_(next_k);
  Tensor discount = at::rsub(terminated, 1.0).mul_(gamma).reshape({k, n});
  Tensor rewards_k = rewards.reshape({k, n});
  const double half_log_2pi = 0.9189385332046727, log2 = 0.6931471805599453;
  Tensor lp_const = noise.square().sum(-1).mul_(-0.5).sub_(act_dim * (half_log_2pi + 2.0 * log2));
  Tensor grad_q = at::empty({n_critics, 2 * n, 1}, opts);
  Tensor grad_td = grad_q.narrow(1, 0, n).select(2, 0);
  Tensor grad_min = grad_q.narrow(1, n, n).select(2, 0);
  Tensor grad_actor_out = at::empty({n, 2 * act_dim}, opts);
  Tensor grad_u = grad_actor_out.narrow(1, 0, act_dim);
  Tensor grad_log_std = grad_actor_out.narrow(1, act_dim, act_dim);
  Tensor w0_action_t = qf_wt[0].narrow(2, obs_dim, act_dim);
  Tensor td_scale_t = at::scalar_tensor(2.0 / static_cast<double>(n_critics * n), opts);
  TensorList adam_p{flat_param}, adam_g{flat_grad}, adam_m{exp_avg}, adam_v{exp_avg_sq}, adam_s{steps.select(0, 0)};
  Tensor metrics = at::empty({0}, opts);
  for (int64_t i = 0; i < k; ++i) {
    Tensor alpha = log_alpha.exp();
    TensorList a_acts = forward(actor_in.select(0, i), actor_w, actor_b, la, false);
    const Tensor& out = a_acts.back();
    Tensor mean = out.narrow(1, 0, act_dim);
    Tensor raw_log_std = out.narrow(1, act_dim, act_dim);
    Tensor log_std = raw_log_std.clamp(log_std_min, log_std_max);
    Tensor scaled_noise = log_std.exp().mul_(noise.select(0, i));
    Tensor u = mean + scaled_noise;
    Tensor action = at::tanh(u);
    Tensor half = at::sub(u + at::softplus(u * -2.0), log_std, 0.5).sum(-1);
    Tensor log_prob_both = at::add(lp_const.select(0, i), half, 2.0);
    Tensor log_prob = log_prob_both.narrow(0, 0, n);
    // Target: r + gamma (1 - terminated) (min_k Q'_k(s', a') - alpha log pi(a'|s')).
    Tensor t_in = target_in.select(0, i);
    t_in.narrow(1, obs_dim, act_dim).copy_(action.narrow(0, n, n));
    Tensor t_out = forward(t_in.expand({n_critics, n, dim}), target_w, target_b, lq, true).back();
    Tensor next_v = at::addcmul(std::get<0>(t_out.min(0)).squeeze(-1), alpha, log_prob_both.narrow(0, n, n), -1.0);
    Tensor target = at::addcmul(rewards_k.select(0, i), discount.select(0, i), next_v);
    if (bound_target) target.clamp_(target_lo, target_hi);  // SACConfig.target_bounds: clamp(y, lo, hi)
    // Both critic passes at once: rows [:n] at (s, a), rows [n:] at (s, pi(s)).
    Tensor c_in = critic_in.select(0, i);
    c_in.narrow(0, n, n).narrow(1, obs_dim, act_dim).copy_(action.narrow(0, 0, n));
    TensorList q_acts = forward(c_in.expand({n_critics, 2 * n, dim}), qf_w, qf_b, lq, true);
    Tensor q_both = q_acts.back().squeeze(-1);
    Tensor qf = q_both.narrow(1, 0, n);
    auto min_pi = q_both.narrow(1, n, n).min(0);
    Tensor min_qf_pi = std::get<0>(min_pi), argmin = std::get<1>(min_pi);
    TensorList v_acts = forward(a_acts[0].narrow(0, 0, n), vf_w, vf_b, lv, false);
    Tensor value_target = at::addcmul(min_qf_pi, alpha, log_prob, -1.0);
    Tensor log_prob_mean = log_prob.mean();

    // Backward.
    Tensor td_error = qf - target;
    at::mul_out(grad_td, td_error, td_scale_t);
    grad_min.zero_().scatter_(0, argmin.unsqueeze(0), -1.0 / static_cast<double>(n));
    Tensor grad_z0 = backward(q_acts, grad_q, qf_wt, qf_gw, qf_gb, lq, n, true);
    Tensor grad_pi = at::bmm(grad_z0.narrow(1, n, n), w0_action_t).sum(0);
    Tensor g_lp = alpha / static_cast<double>(n);
    Tensor a_pi = action.narrow(0, 0, n);
    at::sub_out(grad_u, grad_pi, a_pi * at::sub(a_pi * grad_pi, g_lp, 2.0));
    at::mul_out(grad_log_std, grad_u, scaled_noise.narrow(0, 0, n));
    grad_log_std.sub_(g_lp).mul_(raw_log_std.narrow(0, 0, n) == log_std.narrow(0, 0, n));
    backward(a_acts, grad_actor_out, actor_wt, actor_gw, actor_gb, la, n, false);
    Tensor value_error = v_acts.back().squeeze(-1) - value_target;
    backward(v_acts, value_error.mul(2.0 / static_cast<double>(n)).unsqueeze(-1), vf_wt, vf_gw, vf_gb, lv, n, false);
    Tensor alpha_coef = at::add(log_prob_mean, target_entropy).neg_();
    if (autotune) alpha_grad.copy_(alpha_coef);

    if (i == k - 1) {
      Tensor alpha_loss = autotune ? log_alpha * alpha_coef : at::zeros({}, opts);
      metrics = at::stack({td_error.square().mean(), alpha * log_prob_mean - min_qf_pi.mean(), alpha_loss,
                           value_error.square().mean(), alpha, qf.mean(), log_prob_mean.neg()});
    }

    adam_and_polyak(steps, fused_adam, adam_p, adam_g, adam_m, adam_v, adam_s, flat_param, flat_grad, exp_avg,
                    exp_avg_sq, flat_qf, flat_target, lr, beta1, beta2, eps, tau);
  }
  return metrics;
}

}  // namespace

TORCH_LIBRARY(arl_sac, m) {
  m.def("sac_steps", &sac_steps);
}
"""
