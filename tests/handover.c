/* What a lockstep handover costs on this machine, the ways plant and controller can hand a
 * period to each other: a system call, sched_yield with nothing else to run, two processes on
 * one core handing over by sched_yield (a context switch each way), and two processes on two
 * cores spinning on a shared word (no system call). Each figure is the median of REPEATS
 * measurements of N handovers, in ns. Built and run by tests/handover.sh. */
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

enum { REPEATS = 5 };

static double now(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec + t.tv_nsec * 1e-9;
}

static void pin(int cpu) {
  cpu_set_t s;
  CPU_ZERO(&s);
  CPU_SET(cpu, &s);
  if (sched_setaffinity(0, sizeof s, &s) != 0) {
    perror("handover: sched_setaffinity");
    exit(2);
  }
}

static int cmp(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

static double median(double *v) {
  qsort(v, REPEATS, sizeof *v, cmp);
  return v[REPEATS / 2];
}

/* ns per handover of `n` round trips between this process on `cpu_a` and a child on `cpu_b`
 * over a shared word, each side yielding between polls when `yield` is set. */
static double ping_pong(volatile long *word, int cpu_a, int cpu_b, int yield, long n) {
  *word = 0;
  pid_t p = fork();
  if (p < 0) {
    perror("handover: fork");
    exit(2);
  }
  if (p == 0) {
    pin(cpu_b);
    for (long i = 0; i < n; i++) {
      while (*word != 2 * i + 1)
        if (yield) sched_yield();
      *word = 2 * i + 2;
    }
    _exit(0);
  }
  pin(cpu_a);
  /* The child is pinned and running before the clock starts: one round first. */
  double t0 = 0;
  for (long i = 0; i < n; i++) {
    if (i == 1) t0 = now();
    *word = 2 * i + 1;
    while (*word != 2 * i + 2)
      if (yield) sched_yield();
  }
  double t1 = now();
  waitpid(p, NULL, 0);
  return (t1 - t0) / (2.0 * (n - 1)) * 1e9;
}

int main(void) {
  long cpus = sysconf(_SC_NPROCESSORS_ONLN);
  volatile long *word =
      mmap(NULL, 4096, PROT_READ | PROT_WRITE, MAP_SHARED | MAP_ANONYMOUS, -1, 0);
  if (word == MAP_FAILED) {
    perror("handover: mmap");
    return 2;
  }
  double v[REPEATS];
  const long n = 200000;
  pin(0);
  for (int r = 0; r < REPEATS; r++) {
    double t0 = now();
    for (long i = 0; i < n; i++) syscall(SYS_getppid);
    v[r] = (now() - t0) / n * 1e9;
  }
  printf("system call (getppid)                                %8.0f ns\n", median(v));
  for (int r = 0; r < REPEATS; r++) {
    double t0 = now();
    for (long i = 0; i < n; i++) sched_yield();
    v[r] = (now() - t0) / n * 1e9;
  }
  printf("sched_yield, nothing else to run                     %8.0f ns\n", median(v));
  for (int r = 0; r < REPEATS; r++) v[r] = ping_pong(word, 0, 0, 1, 50000);
  printf("handover on one core, two processes, sched_yield     %8.0f ns\n", median(v));
  if (cpus >= 2) {
    for (int r = 0; r < REPEATS; r++) v[r] = ping_pong(word, 0, 1, 0, 200000);
    printf("handover across two cores, two processes, spinning   %8.0f ns\n", median(v));
  } else {
    printf("handover across two cores: skipped, one CPU online\n");
  }
  return 0;
}
