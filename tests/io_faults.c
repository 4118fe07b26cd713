/* Faults at the n-th write to a trajectory, for tests (loaded with LD_PRELOAD).

   PBF_FAULT=kill: SIGKILL the process at its PBF_FAULT_AT-th write to a file whose name ends in
   .h5 or .part (1 = the first), before that write happens: every moment a run writes its file
   is a moment it can be killed at.
   PBF_FAULT=eio: from that write on, every such write fails with EIO (a failing disk).
   PBF_FAULT=shutdown: from that write on, every read, write, truncate and sync of such a file
   fails with EIO (a file system shut down under the run, as ext4 does on a fatal error).
   PBF_FAULT_COUNT=FILE: at exit, write the number of such writes seen to FILE.

   HDF5 writes through pwrite (or write); both are wrapped, and for "shutdown" its reads
   (pread, read), ftruncate and the syncs too; the real ones found with dlsym. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <unistd.h>

static long seen = 0;
static int shut_down = 0;  /* "shutdown" reached: everything on a trajectory fails */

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
    if (strcmp(kind, "shutdown") == 0) shut_down = 1;
    if (strcmp(kind, "eio") == 0 || shut_down) { errno = EIO; return -1; }
    return 0;
}

/* 0: go ahead; -1: fail with EIO (any other call on a trajectory once shut down) */
static int shut(int fd) {
    if (!shut_down || !is_trajectory(fd)) return 0;
    errno = EIO;
    return -1;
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

ssize_t pread(int fd, void *buf, size_t size, off_t offset) {
    static ssize_t (*real)(int, void *, size_t, off_t);
    if (!real) real = dlsym(RTLD_NEXT, "pread");
    return shut(fd) ? -1 : real(fd, buf, size, offset);
}

ssize_t pread64(int fd, void *buf, size_t size, off_t offset) {
    static ssize_t (*real)(int, void *, size_t, off_t);
    if (!real) real = dlsym(RTLD_NEXT, "pread64");
    return shut(fd) ? -1 : real(fd, buf, size, offset);
}

ssize_t read(int fd, void *buf, size_t size) {
    static ssize_t (*real)(int, void *, size_t);
    if (!real) real = dlsym(RTLD_NEXT, "read");
    return shut(fd) ? -1 : real(fd, buf, size);
}

int ftruncate(int fd, off_t length) {
    static int (*real)(int, off_t);
    if (!real) real = dlsym(RTLD_NEXT, "ftruncate");
    return shut(fd) ? -1 : real(fd, length);
}

int ftruncate64(int fd, off_t length) {
    static int (*real)(int, off_t);
    if (!real) real = dlsym(RTLD_NEXT, "ftruncate64");
    return shut(fd) ? -1 : real(fd, length);
}

int fsync(int fd) {
    static int (*real)(int);
    if (!real) real = dlsym(RTLD_NEXT, "fsync");
    return shut(fd) ? -1 : real(fd);
}

int fdatasync(int fd) {
    static int (*real)(int);
    if (!real) real = dlsym(RTLD_NEXT, "fdatasync");
    return shut(fd) ? -1 : real(fd);
}
