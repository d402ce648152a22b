/* Counts heap allocations of a process (LD_PRELOAD), for checking that `runtime serve` allocates
 * nothing per frame. Prints "malloc_count: N" to stderr at exit (a signal handler would not do:
 * iceoryx2 installs its own for every catchable signal).
 *   gcc -O2 -shared -fPIC -o /tmp/malloc_count.so benches/malloc_count.c
 *   LD_PRELOAD=/tmp/malloc_count.so runtime serve ... --max-frames 100
 */
#define _GNU_SOURCE
#include <stdatomic.h>
#include <stddef.h>
#include <unistd.h>

extern void *__libc_malloc(size_t);
extern void *__libc_calloc(size_t, size_t);
extern void *__libc_realloc(void *, size_t);
extern void *__libc_memalign(size_t, size_t);

static atomic_ulong count;

void *malloc(size_t n) { atomic_fetch_add_explicit(&count, 1, memory_order_relaxed); return __libc_malloc(n); }
void *calloc(size_t a, size_t b) { atomic_fetch_add_explicit(&count, 1, memory_order_relaxed); return __libc_calloc(a, b); }
void *realloc(void *p, size_t n) { atomic_fetch_add_explicit(&count, 1, memory_order_relaxed); return __libc_realloc(p, n); }
void *memalign(size_t a, size_t n) { atomic_fetch_add_explicit(&count, 1, memory_order_relaxed); return __libc_memalign(a, n); }
void *aligned_alloc(size_t a, size_t n) { return memalign(a, n); }
int posix_memalign(void **out, size_t a, size_t n) {
    void *p = memalign(a, n);
    if (!p) return 12; /* ENOMEM */
    *out = p;
    return 0;
}

static void report(void) {
    char buf[48] = "malloc_count: ";
    char digits[24];
    unsigned long v = atomic_load(&count);
    int n = 0;
    do { digits[n++] = (char)('0' + v % 10); v /= 10; } while (v);
    int k = 14;
    while (n) buf[k++] = digits[--n];
    buf[k++] = '\n';
    (void)!write(2, buf, (size_t)k);
}
__attribute__((destructor)) static void fini(void) { report(); }
