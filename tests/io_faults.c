/* Faults at the n-th write to a trajectory, for tests (loaded with LD_PRELOAD).

   PBF_FAULT=kill: SIGKILL the process at its PBF_FAULT_AT-th write to a file whose name ends in
   .h5 or .part (1 = the first), before that write happens: every moment a run writes its file
   is a moment it can be killed at.
   PBF_FAULT=eio: from that write on, every such write fails with EIO (a failing disk).
   PBF_FAULT_COUNT=FILE: at exit, write the number of such writes seen to FILE.

   HDF5 writes through pwrite (or write); both are wrapped, the real ones found with dlsym. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

static long seen = 0;

static int is_trajectory(int fd) {
    char link[64], name[4096];
    snprintf(link, sizeof link, "/proc/self/fd/%d", fd);
    ssize_t n = readlink(link, name, sizeof name - 1);
    if (n <= 0) return 0;
    name[n] = 0;
    if (n > 10 && strcmp(name + n - 10, " (deleted)") == 0) name[n -= 10] = 0;
    return (n > 3 && strcmp(name + n - 3, ".h5") == 0) ||
           (n > 5 && strcmp(name + n - 5, ".part") == 0);
}

/* 0: go ahead; -1: fail with EIO (or the process is killed here) */
static int fault(int fd) {
    if (!is_trajectory(fd)) return 0;
    seen++;
    const char *kind = getenv("PBF_FAULT"), *at = getenv("PBF_FAULT_AT");
    if (!kind || !at || seen < atol(at)) return 0;
    if (strcmp(kind, "kill") == 0) kill(getpid(), SIGKILL);
    if (strcmp(kind, "eio") == 0) { errno = EIO; return -1; }
    return 0;
}

__attribute__((destructor)) static void report(void) {
    const char *count = getenv("PBF_FAULT_COUNT");
    if (!count) return;
    FILE *out = fopen(count, "w");
    if (out) { fprintf(out, "%ld\n", seen); fclose(out); }
}

ssize_t pwrite(int fd, const void *buf, size_t size, off_t offset) {
    static ssize_t (*real)(int, const void *, size_t, off_t);
    if (!real) real = dlsym(RTLD_NEXT, "pwrite");
    return fault(fd) ? -1 : real(fd, buf, size, offset);
}

ssize_t pwrite64(int fd, const void *buf, size_t size, off_t offset) {
    static ssize_t (*real)(int, const void *, size_t, off_t);
    if (!real) real = dlsym(RTLD_NEXT, "pwrite64");
    return fault(fd) ? -1 : real(fd, buf, size, offset);
}

ssize_t write(int fd, const void *buf, size_t size) {
    static ssize_t (*real)(int, const void *, size_t);
    if (!real) real = dlsym(RTLD_NEXT, "write");
    return fault(fd) ? -1 : real(fd, buf, size);
}
