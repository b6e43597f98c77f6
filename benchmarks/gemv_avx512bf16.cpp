// A hand-written bf16 GEMV at batch 1 for benchmarks/gemv_kernels.py: y = W x, W row-major (out x in),
// four rows at a time through AVX512-BF16 dot products (vdpbf16ps) with float32 accumulators, rows split
// over torch's threads (OpenMP: built with -fopenmp, or at::parallel_for runs on one thread). Optionally,
// each thread prefetches the start of its share of the weight read next, so that the next call does not
// start on cold lines. Benchmark only: the refresh does not use it.
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <immintrin.h>

#include <algorithm>

namespace {

constexpr int64_t kRows = 4;
constexpr int64_t kAhead = 256;  // elements of a row prefetched ahead of the loads

inline void rows4(const uint16_t* w, const uint16_t* x, int64_t k, at::BFloat16* y) {
  __m512 acc[kRows];
  for (int i = 0; i < kRows; ++i) acc[i] = _mm512_setzero_ps();
  for (int64_t c = 0; c < k; c += 32) {
    const __m512bh xv = (__m512bh)_mm512_loadu_si512(x + c);
    for (int i = 0; i < kRows; ++i) {
      const uint16_t* p = w + i * k + c;
      _mm_prefetch(reinterpret_cast<const char*>(p + kAhead), _MM_HINT_T0);
      acc[i] = _mm512_dpbf16_ps(acc[i], (__m512bh)_mm512_loadu_si512(p), xv);
    }
  }
  for (int i = 0; i < kRows; ++i) y[i] = at::BFloat16(_mm512_reduce_add_ps(acc[i]));
}

}  // namespace

// weight: (out, in) bf16, contiguous, in % 32 == 0, out % 4 == 0; x: (1, in) bf16; all on the CPU. next: the weight
// read next (any bf16 tensor), of which each thread prefetches `ahead` bytes of its share; ahead 0: none.
torch::Tensor gemv(const torch::Tensor& weight, const torch::Tensor& x, const torch::Tensor& next,
                   int64_t ahead) {
  TORCH_CHECK(weight.scalar_type() == at::kBFloat16 && x.scalar_type() == at::kBFloat16 &&
                  next.scalar_type() == at::kBFloat16,
              "gemv: weight, x and next must be bfloat16");
  TORCH_CHECK(weight.device().is_cpu() && x.device().is_cpu() && next.device().is_cpu(),
              "gemv: weight, x and next must be CPU tensors");
  TORCH_CHECK(weight.dim() == 2 && weight.is_contiguous() && x.is_contiguous() && next.is_contiguous(),
              "gemv: weight must be a contiguous (out, in) matrix, x and next contiguous");
  const int64_t n = weight.size(0), k = weight.size(1);
  TORCH_CHECK(k % 32 == 0 && n % kRows == 0 && x.dim() == 2 && x.size(0) == 1 && x.size(1) == k,
              "gemv: need in % 32 == 0, out % 4 == 0 and x of shape (1, in); got weight (", n, ", ", k,
              "), x ", x.sizes());
  auto y = torch::empty({1, n}, x.options());
  const auto* w = static_cast<const uint16_t*>(weight.data_ptr());
  const auto* xv = static_cast<const uint16_t*>(x.data_ptr());
  const auto* nx = static_cast<const char*>(next.data_ptr());
  const int64_t next_bytes = next.numel() * 2;
  auto* out = y.data_ptr<at::BFloat16>();
  const int64_t blocks = n / kRows;
  at::parallel_for(0, blocks, 16, [&](int64_t begin, int64_t end) {
    // This thread's share of `next`, prefetched over its last quarter of rows.
    int64_t cursor = next_bytes * begin / blocks;
    const int64_t stop = std::min(next_bytes * end / blocks, cursor + ahead);
    const int64_t tail = std::max<int64_t>(1, (end - begin) / 4);
    const int64_t per_block = ((stop - cursor) / tail + 63) / 64 * 64;
    for (int64_t b = begin; b < end; ++b) {
      rows4(w + b * kRows * k, xv, k, out + b * kRows);
      if (ahead > 0 && b >= end - tail) {
        for (int64_t c = 0; c < per_block && cursor < stop; c += 64, cursor += 64) {
          _mm_prefetch(nx + cursor, _MM_HINT_T1);
        }
      }
    }
  });
  return y;
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) { m.def("gemv", &gemv, "bf16 GEMV at batch 1 (AVX512-BF16)"); }
