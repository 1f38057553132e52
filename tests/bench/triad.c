/* One core's memory bandwidth, as a yardstick for the DEM force pass (BENCHMARKS.md,
 * "Session 14: the scaling"): a[i] = b[i] + 3 c[i] over three arrays of BYTES bytes each,
 * REPS times; prints the bytes read and written (24 per element) per second.
 *
 *   gcc -O2 -march=native tests/bench/triad.c -o /tmp/triad
 *   /tmp/triad 400000000 3     # from memory
 *   /tmp/triad 4000000 200     # from cache
 */
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec + t.tv_nsec * 1e-9;
}

int main(int argc, char **argv) {
    if (argc != 3) {
        fprintf(stderr, "usage: %s BYTES REPS\n", argv[0]);
        return 2;
    }
    size_t n = (size_t)atol(argv[1]) / sizeof(double);
    int reps = atoi(argv[2]);
    double *a = malloc(n * sizeof *a), *b = malloc(n * sizeof *b), *c = malloc(n * sizeof *c);
    if (!a || !b || !c || n == 0 || reps < 1) {
        fprintf(stderr, "bad size or out of memory\n");
        return 1;
    }
    for (size_t i = 0; i < n; i++) {
        a[i] = (double)i;
        b[i] = 1.0;
        c[i] = 2.0;
    }
    double t0 = now();
    for (int r = 0; r < reps; r++)
        for (size_t i = 0; i < n; i++)
            a[i] = b[i] + 3.0 * c[i];
    double t1 = now();
    printf("arrays of %zu B: triad %.2f GB/s (check %g)\n", n * sizeof(double),
           24.0 * n * reps / (t1 - t0) / 1e9, a[n / 2]);
    return 0;
}
