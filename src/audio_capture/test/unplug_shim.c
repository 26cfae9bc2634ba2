/* LD_PRELOAD shim for the tests: while the file FAKEMIC_UNPLUGGED exists, the capture
   device acts like an unplugged USB microphone. alsa-lib's `file` PCM only logs a failed
   read of its infile, so the fault is injected where a real unplug shows: the PCM calls
   PortAudio makes (it reads by mmap) fail with -ENODEV, and the FIFO FAKEMIC_PATH cannot be opened, so
   PortAudio no longer lists the device until the flag file is removed. */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <stdarg.h>
#include <stdlib.h>
#include <string.h>
#include <sys/types.h>
#include <unistd.h>

typedef struct _snd_pcm snd_pcm_t; /* no alsa headers needed: only pointers pass through */
typedef long snd_pcm_sframes_t;
typedef unsigned long snd_pcm_uframes_t;

/* libasound arrives by dlopen (ctypes -> PortAudio), outside RTLD_NEXT's reach. */
static void *alsa(const char *name) {
    void *lib = dlopen("libasound.so.2", RTLD_LAZY | RTLD_NOLOAD);
    return lib ? dlsym(lib, name) : 0;
}

static int unplugged(void) {
    const char *flag = getenv("FAKEMIC_UNPLUGGED");
    return flag && access(flag, F_OK) == 0;
}

static int is_mic(const char *path) {
    const char *mic = getenv("FAKEMIC_PATH");
    return mic && path && strcmp(path, mic) == 0;
}

#define OPEN_WRAPPER(name, ...)                                                   \
    mode_t mode = 0;                                                              \
    if (flags & (O_CREAT | O_TMPFILE)) {                                          \
        va_list ap; va_start(ap, flags); mode = va_arg(ap, mode_t); va_end(ap);  \
    }                                                                             \
    if (is_mic(path) && unplugged()) { errno = ENOENT; return -1; }               \
    static int (*real)() = 0;                                                     \
    if (!real) real = dlsym(RTLD_NEXT, name);                                     \
    return real(__VA_ARGS__, mode);

int open(const char *path, int flags, ...) { OPEN_WRAPPER("open", path, flags) }
int open64(const char *path, int flags, ...) { OPEN_WRAPPER("open64", path, flags) }
int openat(int dirfd, const char *path, int flags, ...) { OPEN_WRAPPER("openat", dirfd, path, flags) }
int openat64(int dirfd, const char *path, int flags, ...) { OPEN_WRAPPER("openat64", dirfd, path, flags) }

typedef struct _snd_pcm_channel_area snd_pcm_channel_area_t;

int snd_pcm_mmap_begin(snd_pcm_t *pcm, const snd_pcm_channel_area_t **areas,
                       snd_pcm_uframes_t *offset, snd_pcm_uframes_t *frames) {
    static int (*real)(snd_pcm_t *, const snd_pcm_channel_area_t **, snd_pcm_uframes_t *,
                       snd_pcm_uframes_t *) = 0;
    if (!real) real = alsa("snd_pcm_mmap_begin");
    return unplugged() ? -ENODEV : real(pcm, areas, offset, frames);
}
