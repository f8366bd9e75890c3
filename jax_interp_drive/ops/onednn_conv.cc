// oneDNN 2-D convolutions and transposed convolutions (oneDNN's deconvolution) as XLA FFI custom
// calls: forward, backward-data, backward-weights of each.
//
// Layouts (NHWC end to end, as the Flax networks hold them):
//   x  (N, H, W, C_in)     dy (N, H_out, W_out, C_out)     w (KH, KW, C_in, C_out)  (HWIO)
// A transposed convolution scatters x[i] to y[stride · i − pad_low + tap]: H_out =
// stride · (H − 1) + KH − pad_top − pad_bottom; it computes no zero taps.
// Inputs are f32 or bf16 (both of one call the same); results are f32 or bf16 (oneDNN accumulates
// in f32). Attributes: stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right (int64).
//
// Each distinct problem (pass, shapes, dtypes, strides, padding) gets its primitives built once and
// cached; the weights are reordered between HWIO and the primitive's preferred blocked layout.
// One convolution runs at a time (a process-wide mutex): oneDNN uses every core for it, and two
// convolutions scheduled at once by XLA's thread pool would oversubscribe them.
// Builds against oneDNN 2.x (Debian's libdnnl-dev) and 3.x (PyPI's onednn-devel).

#include <oneapi/dnnl/dnnl.hpp>

#include <array>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <string>
#include <tuple>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;
using Tag = dnnl::memory::format_tag;

namespace {

enum class Pass { kForward, kBackwardData, kBackwardWeights };

struct Problem {
  Pass pass;
  bool transposed;  // deconvolution (transposed convolution) rather than convolution
  memory::data_type in_type, out_type;
  memory::dims src, weights, dst;  // logical oneDNN dims: {N, C, H, W}, {O, I, KH, KW}, {N, O, Ho, Wo}
  memory::dims strides, pad_l, pad_r;
  auto key() const { return std::tie(pass, transposed, in_type, out_type, src, weights, dst, strides, pad_l, pad_r); }
  bool operator<(const Problem& other) const { return key() < other.key(); }
};

struct Runtime {
  dnnl::engine engine{dnnl::engine::kind::cpu, 0};
  dnnl::stream stream{engine};
};

Runtime& runtime() {
  static Runtime* instance = new Runtime();  // never destroyed: XLA may call in at process exit
  return *instance;
}

// The primitive of one problem plus the weight reorder around it and its blocked weight buffer.
struct Plan {
  dnnl::primitive conv;
  dnnl::reorder reorder;
  memory::desc src_md, weights_md, dst_md, blocked_md;  // *_md plain NHWC / HWIO descriptors
  memory blocked;  // weights (or weight gradient) in the primitive's own layout
};

memory::desc plain(const memory::dims& dims, memory::data_type type, bool weights) {
  return memory::desc(dims, type, weights ? Tag::hwio : Tag::nhwc);
}

memory::desc any_weights(const memory::dims& dims, memory::data_type type) {
  return memory::desc(dims, type, Tag::any);
}

// oneDNN 3 takes the engine and all shapes in primitive_desc; oneDNN 2 takes an op descriptor first.
#if DNNL_VERSION_MAJOR >= 3
#define DNNL_PD(primitive, engine, ...) typename primitive::primitive_desc(engine, __VA_ARGS__)
#define DNNL_PD_HINT(primitive, engine, hint, ...) typename primitive::primitive_desc(engine, __VA_ARGS__, hint)
#else
#define DNNL_PD(primitive, engine, ...) \
  typename primitive::primitive_desc(typename primitive::desc(__VA_ARGS__), engine)
#define DNNL_PD_HINT(primitive, engine, hint, ...) \
  typename primitive::primitive_desc(typename primitive::desc(__VA_ARGS__), engine, hint)
#endif

// One plan for convolution (Fwd = convolution_forward, ...) or deconvolution primitives: their
// descriptors take the same arguments.
template <class Fwd, class BwdData, class BwdWeights>
std::unique_ptr<Plan> make_plan_of(const Problem& p, dnnl::algorithm direct) {
  auto& rt = runtime();
  auto plan = std::make_unique<Plan>();
  const memory::dims dilation = {0, 0};
  const bool forward = p.pass == Pass::kForward;
  // Forward reads in_type src/weights and writes out_type dst; backward-data reads in_type dst
  // and weights, writes out_type src; backward-weights reads in_type src and dst, writes out_type weights.
  const auto src_type = p.pass == Pass::kBackwardData ? p.out_type : p.in_type;
  const auto weights_type = p.pass == Pass::kBackwardWeights ? p.out_type : p.in_type;
  const auto dst_type = forward ? p.out_type : p.in_type;
  plan->src_md = plain(p.src, src_type, false);
  plan->weights_md = plain(p.weights, weights_type, true);
  plan->dst_md = plain(p.dst, dst_type, false);
  // The forward primitive (for backward passes: the hint, all in in_type as a forward would run).
  auto fwd_pd = DNNL_PD(Fwd, rt.engine, dnnl::prop_kind::forward_training, direct,
                        plain(p.src, p.in_type, false), any_weights(p.weights, p.in_type),
                        plain(p.dst, forward ? p.out_type : p.in_type, false), p.strides, dilation, p.pad_l,
                        p.pad_r);
  // Weights are reordered into the primitive's blocked layout; backward-weights' result out of it.
  bool weights_out = false;
  if (forward) {
    plan->blocked_md = fwd_pd.weights_desc();
    plan->conv = Fwd(fwd_pd);
  } else if (p.pass == Pass::kBackwardData) {
    auto pd = DNNL_PD_HINT(BwdData, rt.engine, fwd_pd, direct, plan->src_md,
                           any_weights(p.weights, p.in_type), plan->dst_md, p.strides, dilation, p.pad_l,
                           p.pad_r);
    plan->blocked_md = pd.weights_desc();
    plan->conv = BwdData(pd);
  } else {
    auto pd = DNNL_PD_HINT(BwdWeights, rt.engine, fwd_pd, direct, plan->src_md,
                           any_weights(p.weights, p.out_type), plan->dst_md, p.strides, dilation, p.pad_l,
                           p.pad_r);
    plan->blocked_md = pd.diff_weights_desc();
    plan->conv = BwdWeights(pd);
    weights_out = true;
  }
  const auto& from = weights_out ? plan->blocked_md : plan->weights_md;
  const auto& to = weights_out ? plan->weights_md : plan->blocked_md;
  plan->reorder = dnnl::reorder(dnnl::reorder::primitive_desc(rt.engine, from, rt.engine, to));
  plan->blocked = memory(plan->blocked_md, rt.engine);
  return plan;
}

std::unique_ptr<Plan> make_plan(const Problem& p) {
  if (p.transposed) {
    return make_plan_of<dnnl::deconvolution_forward, dnnl::deconvolution_backward_data,
                        dnnl::deconvolution_backward_weights>(p, dnnl::algorithm::deconvolution_direct);
  }
  return make_plan_of<dnnl::convolution_forward, dnnl::convolution_backward_data,
                      dnnl::convolution_backward_weights>(p, dnnl::algorithm::convolution_direct);
}

std::mutex& conv_mutex() {
  static std::mutex* m = new std::mutex();
  return *m;
}

std::map<Problem, std::unique_ptr<Plan>>& plans() {
  static auto* cache = new std::map<Problem, std::unique_ptr<Plan>>();
  return *cache;
}

ffi::ErrorOr<memory::data_type> dnnl_type(ffi::DataType type, const char* what) {
  if (type == ffi::DataType::F32) return memory::data_type::f32;
  if (type == ffi::DataType::BF16) return memory::data_type::bf16;
  return ffi::Unexpected(ffi::Error::InvalidArgument(std::string(what) + " must be float32 or bfloat16"));
}

// NHWC dims -> oneDNN {N, C, H, W}; HWIO -> {O, I, KH, KW}.
memory::dims activation_dims(ffi::AnyBuffer::Dimensions d) { return {d[0], d[3], d[1], d[2]}; }
memory::dims weight_dims(ffi::AnyBuffer::Dimensions d) { return {d[3], d[2], d[0], d[1]}; }

ffi::Error run(Pass pass, bool transposed, ffi::AnyBuffer a, ffi::AnyBuffer b, ffi::AnyBuffer out, int64_t stride_h,
               int64_t stride_w, int64_t pad_top, int64_t pad_bottom, int64_t pad_left, int64_t pad_right) {
  if (a.dimensions().size() != 4 || b.dimensions().size() != 4 || out.dimensions().size() != 4) {
    return ffi::Error::InvalidArgument("onednn conv: every operand must have rank 4 (NHWC / HWIO)");
  }
  if (a.element_type() != b.element_type()) {
    return ffi::Error::InvalidArgument("onednn conv: both inputs must have the same dtype");
  }
  auto in_type = dnnl_type(a.element_type(), "onednn conv: inputs");
  if (in_type.has_error()) return in_type.error();
  auto out_type = dnnl_type(out.element_type(), "onednn conv: result");
  if (out_type.has_error()) return out_type.error();
  // Operand roles: forward (x, w) -> y; backward-data (dy, w) -> dx; backward-weights (x, dy) -> dw.
  const ffi::AnyBuffer* x = pass == Pass::kBackwardData ? &out : &a;
  const ffi::AnyBuffer* w = pass == Pass::kBackwardWeights ? &out : &b;
  const ffi::AnyBuffer* y = pass == Pass::kForward ? &out : (pass == Pass::kBackwardData ? &a : &b);
  Problem problem{pass, transposed, in_type.value(), out_type.value(), activation_dims(x->dimensions()),
                  weight_dims(w->dimensions()), activation_dims(y->dimensions()),
                  {stride_h, stride_w}, {pad_top, pad_left}, {pad_bottom, pad_right}};
  try {
    std::lock_guard<std::mutex> lock(conv_mutex());
    auto& slot = plans()[problem];
    if (!slot) slot = make_plan(problem);
    Plan& plan = *slot;
    auto& rt = runtime();
    memory src(plan.src_md, rt.engine, x->untyped_data());
    memory weights(plan.weights_md, rt.engine, w->untyped_data());
    memory dst(plan.dst_md, rt.engine, y->untyped_data());
    if (pass == Pass::kForward) {
      plan.reorder.execute(rt.stream, weights, plan.blocked);
      plan.conv.execute(rt.stream, {{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, plan.blocked}, {DNNL_ARG_DST, dst}});
    } else if (pass == Pass::kBackwardData) {
      plan.reorder.execute(rt.stream, weights, plan.blocked);
      plan.conv.execute(rt.stream, {{DNNL_ARG_DIFF_DST, dst}, {DNNL_ARG_WEIGHTS, plan.blocked},
                                    {DNNL_ARG_DIFF_SRC, src}});
    } else {
      plan.conv.execute(rt.stream, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_DST, dst},
                                    {DNNL_ARG_DIFF_WEIGHTS, plan.blocked}});
      plan.reorder.execute(rt.stream, plan.blocked, weights);
    }
    rt.stream.wait();
  } catch (const dnnl::error& e) {
    return ffi::Error::Internal(std::string("oneDNN: ") + e.what());
  }
  return ffi::Error::Success();
}

template <Pass pass, bool transposed>
ffi::Error conv_handler(ffi::AnyBuffer a, ffi::AnyBuffer b, ffi::Result<ffi::AnyBuffer> out, int64_t stride_h,
                   int64_t stride_w, int64_t pad_top, int64_t pad_bottom, int64_t pad_left, int64_t pad_right) {
  return run(pass, transposed, a, b, *out, stride_h, stride_w, pad_top, pad_bottom, pad_left, pad_right);
}

#define CONV_BINDING             \
  ffi::Ffi::Bind()               \
      .Arg<ffi::AnyBuffer>()     \
      .Arg<ffi::AnyBuffer>()     \
      .Ret<ffi::AnyBuffer>()     \
      .Attr<int64_t>("stride_h") \
      .Attr<int64_t>("stride_w") \
      .Attr<int64_t>("pad_top")  \
      .Attr<int64_t>("pad_bottom") \
      .Attr<int64_t>("pad_left") \
      .Attr<int64_t>("pad_right")

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JidConvForward, (conv_handler<Pass::kForward, false>), CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(JidConvBackwardData, (conv_handler<Pass::kBackwardData, false>), CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(JidConvBackwardWeights, (conv_handler<Pass::kBackwardWeights, false>), CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(JidDeconvForward, (conv_handler<Pass::kForward, true>), CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(JidDeconvBackwardData, (conv_handler<Pass::kBackwardData, true>), CONV_BINDING);
XLA_FFI_DEFINE_HANDLER_SYMBOL(JidDeconvBackwardWeights, (conv_handler<Pass::kBackwardWeights, true>),
                              CONV_BINDING);

// Creates the CPU engine; returns "" or why it could not be created (checked once, at load time).
extern "C" const char* JidOnednnInit() {
  static std::string error = [] {
    try {
      runtime();
      return std::string();
    } catch (const dnnl::error& e) {
      return std::string("oneDNN could not create a CPU engine: ") + e.what();
    }
  }();
  return error.c_str();
}

// The oneDNN build this extension runs on, e.g. "oneDNN 2.6.3, CPU runtime OMP".
extern "C" const char* JidOnednnVersion() {
  static std::string text = [] {
    const dnnl_version_t* v = dnnl_version();
    const char* threading = v->cpu_runtime == DNNL_RUNTIME_OMP ? "OMP"
                            : v->cpu_runtime == DNNL_RUNTIME_TBB ? "TBB"
                            : v->cpu_runtime == DNNL_RUNTIME_SYCL ? "SYCL" : "other";
    return "oneDNN " + std::to_string(v->major) + "." + std::to_string(v->minor) + "." +
           std::to_string(v->patch) + ", CPU runtime " + threading;
  }();
  return text.c_str();
}

// Whether this CPU runs bf16 convolutions and deconvolutions (every pass, f32 results):
// "" where it does, else oneDNN's reason (e.g. no AVX-512 BF16 / AMX). Checked once, on first use.
extern "C" const char* JidOnednnBf16Error() {
  static std::string error = [] {
    const auto bf16 = memory::data_type::bf16, f32 = memory::data_type::f32;
    try {
      for (Pass pass : {Pass::kForward, Pass::kBackwardData, Pass::kBackwardWeights}) {
        make_plan(Problem{pass, false, bf16, f32, {1, 4, 8, 8}, {4, 4, 3, 3}, {1, 4, 4, 4}, {2, 2}, {1, 1}, {0, 0}});
        make_plan(Problem{pass, true, bf16, f32, {1, 4, 4, 4}, {4, 4, 3, 3}, {1, 4, 8, 8}, {2, 2}, {0, 0}, {1, 1}});
      }
      return std::string();
    } catch (const dnnl::error& e) {
      return std::string(e.what());
    }
  }();
  return error.c_str();
}
