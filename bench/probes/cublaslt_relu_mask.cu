// What cuBLASLt does with a ReLU bitmask on this card (kernels/CUBLASLT_RELU_MASK.md, section 5): a strided-
// batched RELU_AUX_BIAS forward writes the mask, a DRELU_BGRAD backward of the same shape reads it, and
// both are checked against float64 on the host, for f32 and TF32 compute and op(A) = N and T.
//
//   nvcc -O2 -arch=sm_90 -o relu_mask bench/probes/cublaslt_relu_mask.cu -lcublasLt
//   ./relu_mask M AUX_LD AUX_BATCH_STRIDE BIAS_BATCH_STRIDE   (the aux ones in bits; n = 37, k = 16, 3 slots)
//
// Each line: the statuses of the two matmuls (cublasStatus_t; 0 is success, 7 an invalid value, 15 not
// supported) and counts of disagreements: mask bits against (z > 0) where z != 0, with the layout
// bit = slot * AUX_BATCH_STRIDE + col * AUX_LD + row, lowest bit of a byte first; D against relu(z); the
// backward's output against mask ? AB : 0; the bias gradient against each row's sum of it; mask bits past
// row M and bias-gradient entries past M that changed; and how many z were exactly 0 with how many of
// those had their bit set. The inputs are small integers, so every product is exact under TF32 too.
#include <cublasLt.h>
#include <cuda_runtime.h>

#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <vector>

namespace {

constexpr int kN = 37, kK = 16, kSlots = 3;
constexpr uint8_t kFill = 0xAA;  // the mask's bytes before the forward
constexpr float kUnset = -99.0f;  // the bias gradient's entries before the backward

cublasLtHandle_t handle;
void* workspace;
constexpr size_t kWorkspace = 1 << 24;

template <typename T>
T* to_device(const std::vector<T>& host) {
  T* p = nullptr;
  cudaMalloc(&p, host.size() * sizeof(T));
  cudaMemcpy(p, host.data(), host.size() * sizeof(T), cudaMemcpyHostToDevice);
  return p;
}

template <typename T>
std::vector<T> to_host(const T* p, size_t n) {
  std::vector<T> out(n);
  cudaMemcpy(out.data(), p, n * sizeof(T), cudaMemcpyDeviceToHost);
  return out;
}

// A column-major rows x cols f32 layout, `slots` of them one after another.
cublasLtMatrixLayout_t layout(int rows, int cols) {
  cublasLtMatrixLayout_t l;
  cublasLtMatrixLayoutCreate(&l, CUDA_R_32F, rows, cols, rows);
  int32_t count = kSlots;
  int64_t stride = int64_t(rows) * cols;
  cublasLtMatrixLayoutSetAttribute(l, CUBLASLT_MATRIX_LAYOUT_BATCH_COUNT, &count, sizeof count);
  cublasLtMatrixLayoutSetAttribute(l, CUBLASLT_MATRIX_LAYOUT_STRIDED_BATCH_OFFSET, &stride, sizeof stride);
  return l;
}

struct Epilogue {
  cublasLtEpilogue_t kind;
  void* bias;
  int64_t bias_stride;
  void* mask;
  int64_t mask_ld, mask_stride;
};

// D = epilogue(op(A) B) for every slot; returns the matmul's status (after the device finished).
int matmul(cublasComputeType_t compute, cublasOperation_t op_a, int m, const float* a, const float* b, float* d,
           const Epilogue& e) {
  cublasLtMatmulDesc_t desc;
  cublasLtMatmulDescCreate(&desc, compute, CUDA_R_32F);
  auto set = [&](cublasLtMatmulDescAttributes_t attr, const void* v, size_t size) {
    cublasLtMatmulDescSetAttribute(desc, attr, v, size);
  };
  set(CUBLASLT_MATMUL_DESC_TRANSA, &op_a, sizeof op_a);
  set(CUBLASLT_MATMUL_DESC_EPILOGUE, &e.kind, sizeof e.kind);
  set(CUBLASLT_MATMUL_DESC_BIAS_POINTER, &e.bias, sizeof e.bias);
  set(CUBLASLT_MATMUL_DESC_BIAS_BATCH_STRIDE, &e.bias_stride, sizeof e.bias_stride);
  set(CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_POINTER, &e.mask, sizeof e.mask);
  set(CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_LD, &e.mask_ld, sizeof e.mask_ld);
  set(CUBLASLT_MATMUL_DESC_EPILOGUE_AUX_BATCH_STRIDE, &e.mask_stride, sizeof e.mask_stride);
  cublasLtMatrixLayout_t la = op_a == CUBLAS_OP_T ? layout(kK, m) : layout(m, kK);
  cublasLtMatrixLayout_t lb = layout(kK, kN), ld = layout(m, kN);
  float one = 1.0f, zero = 0.0f;
  int status = cublasLtMatmul(handle, desc, &one, a, la, b, lb, &zero, d, ld, d, ld, nullptr, workspace, kWorkspace, 0);
  cudaDeviceSynchronize();
  cublasLtMatrixLayoutDestroy(la);
  cublasLtMatrixLayoutDestroy(lb);
  cublasLtMatrixLayoutDestroy(ld);
  cublasLtMatmulDescDestroy(desc);
  return status;
}

void probe(int m, int64_t mask_ld, int64_t mask_stride, int64_t bias_stride, bool tf32, bool transposed) {
  std::vector<float> a(size_t(m) * kK * kSlots), b(size_t(kK) * kN * kSlots);
  std::vector<float> bias(size_t(bias_stride) * kSlots + m);
  for (size_t i = 0; i < a.size(); i++) a[i] = float(int((i * 7 + i / 13) % 3) - 1);
  for (size_t i = 0; i < b.size(); i++) b[i] = float(int((i * 5 + i / 7) % 3) - 1);
  for (size_t i = 0; i < bias.size(); i++) bias[i] = float(int(i % 3) - 1);
  size_t mask_bytes = size_t(mask_stride * kSlots + mask_ld * kN) / 8 + 16;
  std::vector<uint8_t> mask(mask_bytes, kFill);
  std::vector<float> grad_bias(bias.size(), kUnset);
  size_t out_len = size_t(m) * kN * kSlots;

  float *da = to_device(a), *db = to_device(b), *dbias = to_device(bias), *dgrad_bias = to_device(grad_bias);
  float *dd = to_device(std::vector<float>(out_len)), *dg = to_device(std::vector<float>(out_len));
  uint8_t* dmask = to_device(mask);
  auto compute = tf32 ? CUBLAS_COMPUTE_32F_FAST_TF32 : CUBLAS_COMPUTE_32F;
  auto op_a = transposed ? CUBLAS_OP_T : CUBLAS_OP_N;
  int forward = matmul(compute, op_a, m, da, db, dd,
                       {CUBLASLT_EPILOGUE_RELU_AUX_BIAS, dbias, bias_stride, dmask, mask_ld, mask_stride});
  int backward = matmul(compute, op_a, m, da, db, dg,
                        {CUBLASLT_EPILOGUE_DRELU_BGRAD, dgrad_bias, bias_stride, dmask, mask_ld, mask_stride});
  mask = to_host(dmask, mask_bytes);
  std::vector<float> d = to_host(dd, out_len), g = to_host(dg, out_len);
  grad_bias = to_host(dgrad_bias, grad_bias.size());

  auto bit = [&](int64_t index) { return (mask[index / 8] >> (index % 8)) & 1; };
  long bad_mask = 0, bad_d = 0, bad_grad = 0, bad_grad_bias = 0, pad_mask = 0, pad_grad_bias = 0, zeros = 0, zero_bits = 0;
  for (int s = 0; s < kSlots; s++) {
    for (int i = 0; i < m; i++) {
      double row_sum = 0;
      for (int j = 0; j < kN; j++) {
        double p = 0;
        for (int q = 0; q < kK; q++) {
          size_t at = size_t(s) * m * kK + (transposed ? size_t(i) * kK + q : size_t(q) * m + i);
          p += double(a[at]) * b[size_t(s) * kK * kN + size_t(j) * kK + q];
        }
        double z = p + bias[size_t(s) * bias_stride + i];
        int set = bit(s * mask_stride + j * mask_ld + i);
        size_t at = size_t(s) * m * kN + size_t(j) * m + i;
        if (z == 0) {
          zeros++;
          zero_bits += set;
        } else {
          bad_mask += set != (z > 0);
        }
        bad_d += d[at] != float(z > 0 ? z : 0);
        double want = set ? p : 0;
        bad_grad += g[at] != float(want);
        row_sum += want;
      }
      bad_grad_bias += grad_bias[size_t(s) * bias_stride + i] != float(row_sum);
    }
    for (int64_t i = m; i < bias_stride; i++) pad_grad_bias += grad_bias[size_t(s) * bias_stride + i] != kUnset;
    for (int j = 0; j < kN; j++)
      for (int64_t i = m; i < mask_ld; i++) pad_mask += bit(s * mask_stride + j * mask_ld + i) != ((kFill >> (i % 8)) & 1);
  }
  printf("m=%d ld=%lld stride=%lld bias_stride=%lld %s op(A)=%s: forward %d backward %d | mask %ld D %ld dZ %ld dbias %ld "
         "| mask padding %ld dbias padding %ld | z=0: %ld, bit set %ld\n",
         m, (long long)mask_ld, (long long)mask_stride, (long long)bias_stride, tf32 ? "TF32" : "32F", transposed ? "T" : "N",
         forward, backward, bad_mask, bad_d, bad_grad, bad_grad_bias, pad_mask, pad_grad_bias, zeros, zero_bits);
  for (void* p : {(void*)da, (void*)db, (void*)dbias, (void*)dgrad_bias, (void*)dd, (void*)dg, (void*)dmask}) cudaFree(p);
}

}  // namespace

int main(int argc, char** argv) {
  if (argc != 5) {
    fprintf(stderr, "usage: %s M AUX_LD AUX_BATCH_STRIDE BIAS_BATCH_STRIDE (the aux ones in bits)\n", argv[0]);
    return 2;
  }
  cublasLtCreate(&handle);
  cudaMalloc(&workspace, kWorkspace);
  int m = atoi(argv[1]);
  int64_t ld = atoll(argv[2]), stride = atoll(argv[3]), bias_stride = atoll(argv[4]);
  for (bool tf32 : {false, true})
    for (bool transposed : {false, true}) probe(m, ld, stride, bias_stride, tf32, transposed);
  return 0;
}
