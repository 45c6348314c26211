// A small persistent thread pool. Work is split into fixed items; which thread runs an item
// never changes a result, because every item writes only its own outputs.
#pragma once
#include <cstdint>
#include <functional>

namespace posesplat {

// Number of threads used by the kernels (>= 1).
int num_threads();
void set_num_threads(int n);

// Calls fn(begin, end) over [0, n) in chunks of `grain` items, on all pool threads.
void parallel_for(int64_t n, int64_t grain, const std::function<void(int64_t, int64_t)>& fn);

}  // namespace posesplat
