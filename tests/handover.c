/* What a lockstep handover costs on this machine, the ways plant and controller can hand a
 * period to each other: a system call, sched_yield with no partner process, two processes on
 * one core handing over by sched_yield (a context switch each way; the same between two
 * threads, which share an address space, and between processes that each touch 512 pages of
 * their own a turn, to tell the switch from the refill of caches and TLB after it), and two
 * processes on two cores spinning on a shared word (no system call). Each figure is the median of REPEATS
 * measurements, in ns; the machine should be otherwise quiet. Built and run by
 * tests/handover.sh. */
#define _GNU_SOURCE
#include <pthread.h>
#include <sched.h>
#include <stdatomic.h>
#include <stdio.h>
#include <stdlib.h>
#include <sys/mman.h>
#include <sys/syscall.h>
#include <sys/wait.h>
#include <time.h>
#include <unistd.h>

enum { REPEATS = 5 };

/* The child's answer when it could not take its core. */
#define CHILD_FAILED (-1L)

static double now(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec + t.tv_nsec * 1e-9;
}

static int pin(int cpu) {
  cpu_set_t s;
  CPU_ZERO(&s);
  CPU_SET(cpu, &s);
  return sched_setaffinity(0, sizeof s, &s);
}

static int cmp(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

static double median(double *v) {
  qsort(v, REPEATS, sizeof *v, cmp);
  return v[REPEATS / 2];
}

/* Touch one byte in each of `pages` pages of `buf` (a working set between turns). */
static void touch(volatile char *buf, long pages) {
  for (long i = 0; i < pages; i++) buf[i * 4096 + (i * 64) % 4096]++;
}

/* A private buffer of `pages` pages, written once (so that it is mapped), or NULL for none. */
static char *working_set(long pages) {
  if (pages == 0) return NULL;
  char *b = mmap(NULL, pages * 4096, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
  if (b == MAP_FAILED) {
    perror("handover: mmap");
    exit(2);
  }
  for (long i = 0; i < pages; i++) b[i * 4096] = 1;
  return b;
}

struct side {
  _Atomic long *word;
  int cpu, yield;
  long n, pages;
};

/* The partner's side: answer each odd word with the next even one. */
static void *partner(void *arg) {
  struct side *s = arg;
  if (pin(s->cpu) != 0) {
    atomic_store_explicit(s->word, CHILD_FAILED, memory_order_release);
    return NULL;
  }
  char *buf = working_set(s->pages);
  for (long i = 0; i < s->n; i++) {
    while (atomic_load_explicit(s->word, memory_order_acquire) != 2 * i + 1)
      if (s->yield) sched_yield();
    touch(buf, s->pages);
    atomic_store_explicit(s->word, 2 * i + 2, memory_order_release);
  }
  return NULL;
}

/* ns per handover of `n` round trips between this process on `cpu_a` and a partner on
 * `cpu_b` (a child process, or a thread of this one when `thread` is set) over a shared
 * word, each side yielding between polls when `yield` is set and touching `pages` pages of
 * its own between turns. */
static double ping_pong(_Atomic long *word, int cpu_a, int cpu_b, int yield, long n, int thread,
                        long pages) {
  atomic_store(word, 0);
  struct side s = {word, cpu_b, yield, n, pages};
  pthread_t t;
  pid_t p = 0;
  if (thread) {
    if (pthread_create(&t, NULL, partner, &s) != 0) {
      fprintf(stderr, "handover: pthread_create failed\n");
      exit(2);
    }
  } else {
    fflush(stdout); /* the child must not print the parent's buffered lines again */
    p = fork();
    if (p < 0) {
      perror("handover: fork");
      exit(2);
    }
    if (p == 0) {
      partner(&s);
      _exit(atomic_load(word) == CHILD_FAILED ? 2 : 0);
    }
  }
  if (pin(cpu_a) != 0) {
    perror("handover: sched_setaffinity");
    exit(2);
  }
  char *buf = working_set(pages);
  /* The clock starts after the first round trip: the partner is pinned and running. */
  double t0 = 0;
  for (long i = 0; i < n; i++) {
    if (i == 1) t0 = now();
    touch(buf, pages);
    atomic_store_explicit(word, 2 * i + 1, memory_order_release);
    long w;
    while ((w = atomic_load_explicit(word, memory_order_acquire)) != 2 * i + 2) {
      if (w == CHILD_FAILED) {
        fprintf(stderr, "handover: the partner could not be pinned to CPU %d\n", cpu_b);
        exit(2);
      }
      if (yield) sched_yield();
    }
  }
  double t1 = now();
  if (thread) {
    pthread_join(t, NULL);
  } else {
    int status;
    if (waitpid(p, &status, 0) != p || !WIFEXITED(status) || WEXITSTATUS(status) != 0) {
      fprintf(stderr, "handover: the child did not finish cleanly\n");
      exit(2);
    }
  }
  if (buf) munmap(buf, pages * 4096);
  return (t1 - t0) / (2.0 * (n - 1)) * 1e9;
}

int main(void) {
  /* The CPUs this process may run on (a cgroup or taskset may allow fewer than are online). */
  cpu_set_t allowed;
  if (sched_getaffinity(0, sizeof allowed, &allowed) != 0) {
    perror("handover: sched_getaffinity");
    return 2;
  }
  int cpu[2] = {-1, -1}, found = 0;
  for (int c = 0; c < CPU_SETSIZE && found < 2; c++)
    if (CPU_ISSET(c, &allowed)) cpu[found++] = c;
  _Atomic long *word =
      mmap(NULL, 4096, PROT_READ | PROT_WRITE, MAP_SHARED | MAP_ANONYMOUS, -1, 0);
  if (word == MAP_FAILED) {
    perror("handover: mmap");
    return 2;
  }
  double v[REPEATS];
  const long n = 200000;
  if (pin(cpu[0]) != 0) {
    perror("handover: sched_setaffinity");
    return 2;
  }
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
  printf("sched_yield, no partner process                      %8.0f ns\n", median(v));
  for (int r = 0; r < REPEATS; r++) v[r] = ping_pong(word, cpu[0], cpu[0], 1, 50000, 0, 0);
  printf("handover on one core, two processes, sched_yield     %8.0f ns\n", median(v));
  for (int r = 0; r < REPEATS; r++) v[r] = ping_pong(word, cpu[0], cpu[0], 1, 50000, 1, 0);
  printf("  the same, two threads of one process               %8.0f ns\n", median(v));
  for (int r = 0; r < REPEATS; r++) v[r] = ping_pong(word, cpu[0], cpu[0], 1, 20000, 0, 512);
  printf("  two processes, each touching 512 pages a turn      %8.0f ns\n", median(v));
  if (found == 2) {
    for (int r = 0; r < REPEATS; r++) v[r] = ping_pong(word, cpu[0], cpu[1], 0, 200000, 0, 0);
    printf("handover across two cores, two processes, spinning   %8.0f ns\n", median(v));
  } else {
    printf("handover across two cores: skipped, one CPU allowed\n");
  }
  return 0;
}
