/* v4l2emu: a V4L2 capture device in user space, for tests (LD_PRELOAD).
 *
 * Loaded into a process with LD_PRELOAD, it answers open/openat/close/ioctl/mmap/poll/select/
 * read for one device (V4L2EMU_DEVICE: its path, or up to 4 paths separated by ':', the
 * numbers a re-plugged grabber may come back under) and passes every other call to libc (dlsym
 * RTLD_NEXT). The device's fd is a real eventfd (readable while a filled buffer waits), so
 * poll and select on it block and wake like on a kernel node; its buffers live in a memfd that
 * mmap maps, so the frames are shared memory as with a real driver.
 *
 * Frames come from a raw file of 8-bit gray frames (V4L2EMU_FRAMES, V4L2EMU_FRAMES_SIZE=WxH),
 * looped, scaled (nearest neighbour) to the negotiated size and served at the negotiated rate
 * as YUYV (U = V = 128) or GREY; MJPG buffers come from V4L2EMU_MJPEG (records of a 32-bit
 * little-endian length and a JPEG). The modes are those of an analog grabber (720x576 at 25
 * fps, 720x480 at 29.97 fps, V4L2_FIELD_INTERLACED: the two fields from two successive source
 * frames, the earlier one top for 576 lines, bottom for 480) and a 640x480 progressive one
 * (15, 25, 30 fps). V4L2EMU_SIZES ("720x576,720x480") and V4L2EMU_FORMATS ("YUYV") restrict
 * what is offered: a request outside is answered with the nearest mode (a refusal with another
 * size negotiated, as usbtv does).
 *
 * DQBUF gives bytesused, sequence (frames the device produced, dropped ones included) and a
 * CLOCK_MONOTONIC timestamp (the frame's scheduled end; V4L2EMU_CLOCK=realtime: wall time,
 * as a driver off the monotonic clock would). Faults come from a control file
 * (V4L2EMU_CONTROL, lines key=value, read at open and on every frame period):
 *   unplugged=1     open fails with ENODEV, DQBUF/QBUF with ENODEV, poll says POLLERR
 *   stall_ms=N      no frame for N ms       \
 *   corrupt=N       N buffers of garbage     > one-shot: applied when the file's text changes
 *   short=N         N buffers half filled   /  (add a line id=K to repeat one)
 * Events (open, formats asked and given, stream on/off, each buffer dequeued with its
 * timestamp and source frame) are appended to V4L2EMU_LOG.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <fcntl.h>
#include <linux/videodev2.h>
#include <poll.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/eventfd.h>
#include <sys/ioctl.h>
#include <sys/mman.h>
#include <sys/select.h>
#include <sys/stat.h>
#include <time.h>
#include <unistd.h>

#define MAX_FDS 8
#define MAX_BUFS 10
#define MAX_MODES 8

typedef struct {
    unsigned w, h;
    unsigned interlaced;
    unsigned nrates;
    unsigned num[3], den[3];
} mode_t_;

typedef struct {
    int fd;            /* the eventfd handed out; -1: slot free */
    int nonblock;
    /* negotiated format */
    unsigned fourcc, w, h, num, den;
    /* buffers */
    unsigned nbufs;
    size_t buflen, bufstride;
    int memfd;
    unsigned char *mem;
    int state[MAX_BUFS];   /* 0 dequeued by the user, 1 queued, 2 done */
    struct v4l2_buffer done[MAX_BUFS];
    unsigned done_order[MAX_BUFS], ndone;
    unsigned queue_order[MAX_BUFS], nqueued;
    int streaming;
    pthread_t thread;
    int stop;
    uint32_t sequence;
    uint64_t read_next_ns;  /* read() I/O: the next frame's time */
} dev_t_;

static int (*real_open)(const char *, int, ...);
static int (*real_open64)(const char *, int, ...);
static int (*real_openat)(int, const char *, int, ...);
static int (*real_openat64)(int, const char *, int, ...);
static int (*real_close)(int);
static int (*real_ioctl)(int, unsigned long, ...);
static void *(*real_mmap)(void *, size_t, int, int, int, off_t);
static void *(*real_mmap64)(void *, size_t, int, int, int, off_t);
static int (*real_poll)(struct pollfd *, nfds_t, int);
static int (*real_select)(int, fd_set *, fd_set *, fd_set *, struct timeval *);
static ssize_t (*real_read)(int, void *, size_t);

static pthread_once_t once = PTHREAD_ONCE_INIT;
static pthread_mutex_t mu = PTHREAD_MUTEX_INITIALIZER;
static pthread_cond_t cv = PTHREAD_COND_INITIALIZER;
static const char *dev_path;
static char dev_paths[4][256];   /* V4L2EMU_DEVICE: up to 4 paths, ':'-separated, one device */
static int n_paths;
static int realtime_stamps;      /* V4L2EMU_CLOCK=realtime: a driver stamping wall time */
static const char *ctl_path;
static const char *log_path;
static const char *driver_name = "v4l2emu";
static const char *card_name = "v4l2emu analog grabber";
static const unsigned char *frames;
static size_t nframes;
static unsigned fw, fh;
static unsigned char *mjpeg;       /* the MJPG records */
static size_t mjpeg_len;
static size_t mjpeg_off[4096];
static uint32_t mjpeg_size[4096];
static size_t n_mjpeg;
static unsigned min_bufs = 2;
static mode_t_ modes[MAX_MODES];
static unsigned nmodes;
static unsigned fourccs[4];
static unsigned nfourcc;
static dev_t_ devs[MAX_FDS];
static uint64_t frame_counter;     /* source frames served: the video advances across opens */
/* faults */
static int unplugged;
static uint64_t stall_until_ns;
static int corrupt_left, short_left;
static char ctl_text[1024];
static int controls[4] = {128, 128, 128, 0};

static uint64_t now_ns(void) {
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (uint64_t)ts.tv_sec * 1000000000ull + (uint64_t)ts.tv_nsec;
}

static void logf_(const char *fmt, ...) {
    if (!log_path) return;
    char line[512];
    va_list ap;
    va_start(ap, fmt);
    int n = vsnprintf(line, sizeof line - 1, fmt, ap);
    va_end(ap);
    if (n < 0) return;
    if (n > (int)sizeof line - 2) n = sizeof line - 2;
    line[n++] = '\n';
    int fd = real_open(log_path, O_WRONLY | O_APPEND | O_CREAT | O_CLOEXEC, 0644);
    if (fd < 0) return;
    ssize_t w = write(fd, line, (size_t)n);
    (void)w;
    real_close(fd);
}

static const char *fcc(unsigned f, char *out) {
    for (int i = 0; i < 4; i++) out[i] = (char)((f >> (8 * i)) & 0xff);
    out[4] = 0;
    return out;
}

static void add_mode(unsigned w, unsigned h, unsigned il, unsigned n, const unsigned *num,
                     const unsigned *den, const char *only) {
    char name[32];
    snprintf(name, sizeof name, "%ux%u", w, h);
    if (only && *only && !strstr(only, name)) return;
    mode_t_ *m = &modes[nmodes++];
    m->w = w; m->h = h; m->interlaced = il; m->nrates = n;
    for (unsigned i = 0; i < n; i++) { m->num[i] = num[i]; m->den[i] = den[i]; }
}

static void load_frames(void) {
    const char *p = getenv("V4L2EMU_FRAMES"), *s = getenv("V4L2EMU_FRAMES_SIZE");
    if (!p || !s || sscanf(s, "%ux%u", &fw, &fh) != 2 || !fw || !fh) return;
    int fd = real_open(p, O_RDONLY | O_CLOEXEC);
    if (fd < 0) return;
    struct stat st;
    if (fstat(fd, &st) == 0 && (size_t)st.st_size >= (size_t)fw * fh) {
        void *m = real_mmap(NULL, (size_t)st.st_size, PROT_READ, MAP_PRIVATE, fd, 0);
        if (m != MAP_FAILED) {
            frames = m;
            nframes = (size_t)st.st_size / ((size_t)fw * fh);
        }
    }
    real_close(fd);
}

static void load_mjpeg(void) {
    const char *p = getenv("V4L2EMU_MJPEG");
    if (!p) return;
    int fd = real_open(p, O_RDONLY | O_CLOEXEC);
    if (fd < 0) return;
    struct stat st;
    if (fstat(fd, &st) == 0 && st.st_size > 4) {
        void *m = real_mmap(NULL, (size_t)st.st_size, PROT_READ, MAP_PRIVATE, fd, 0);
        if (m != MAP_FAILED) {
            mjpeg = m;
            mjpeg_len = (size_t)st.st_size;
            size_t off = 0;
            while (off + 4 <= mjpeg_len && n_mjpeg < 4096) {
                uint32_t n = (uint32_t)mjpeg[off] | (uint32_t)mjpeg[off + 1] << 8 |
                             (uint32_t)mjpeg[off + 2] << 16 | (uint32_t)mjpeg[off + 3] << 24;
                if (off + 4 + n > mjpeg_len) break;
                mjpeg_off[n_mjpeg] = off + 4;
                mjpeg_size[n_mjpeg++] = n;
                off += 4 + n;
            }
        }
    }
    real_close(fd);
}

static void init(void) {
    real_open = dlsym(RTLD_NEXT, "open");
    real_open64 = dlsym(RTLD_NEXT, "open64");
    real_openat = dlsym(RTLD_NEXT, "openat");
    real_openat64 = dlsym(RTLD_NEXT, "openat64");
    real_close = dlsym(RTLD_NEXT, "close");
    real_ioctl = dlsym(RTLD_NEXT, "ioctl");
    real_mmap = dlsym(RTLD_NEXT, "mmap");
    real_mmap64 = dlsym(RTLD_NEXT, "mmap64");
    real_poll = dlsym(RTLD_NEXT, "poll");
    real_select = dlsym(RTLD_NEXT, "select");
    real_read = dlsym(RTLD_NEXT, "read");
    for (int i = 0; i < MAX_FDS; i++) devs[i].fd = -1;
    dev_path = getenv("V4L2EMU_DEVICE");
    if (dev_path) {
        const char *p = dev_path;
        while (*p && n_paths < 4) {
            const char *e = strchr(p, ':');
            size_t n = e ? (size_t)(e - p) : strlen(p);
            if (n && n < sizeof dev_paths[0]) {
                memcpy(dev_paths[n_paths], p, n);
                dev_paths[n_paths++][n] = 0;
            }
            p += n + (e ? 1 : 0);
        }
    }
    realtime_stamps = getenv("V4L2EMU_CLOCK") && !strcmp(getenv("V4L2EMU_CLOCK"), "realtime");
    ctl_path = getenv("V4L2EMU_CONTROL");
    log_path = getenv("V4L2EMU_LOG");
    if (getenv("V4L2EMU_DRIVER")) driver_name = getenv("V4L2EMU_DRIVER");
    if (getenv("V4L2EMU_CARD")) card_name = getenv("V4L2EMU_CARD");
    if (getenv("V4L2EMU_MIN_BUFFERS")) min_bufs = (unsigned)atoi(getenv("V4L2EMU_MIN_BUFFERS"));
    if (min_bufs < 1) min_bufs = 1;
    if (min_bufs > MAX_BUFS) min_bufs = MAX_BUFS;
    const char *only = getenv("V4L2EMU_SIZES");
    unsigned n1[] = {1}, d25[] = {25}, n1001[] = {1001}, d30000[] = {30000};
    unsigned n3[] = {1, 1, 1}, d3[] = {25, 30, 15};
    add_mode(720, 576, 1, 1, n1, d25, only);
    add_mode(720, 480, 1, 1, n1001, d30000, only);
    add_mode(640, 480, 0, 3, n3, d3, only);
    load_frames();
    load_mjpeg();
    const char *f = getenv("V4L2EMU_FORMATS");
    unsigned all[] = {V4L2_PIX_FMT_YUYV, V4L2_PIX_FMT_GREY, V4L2_PIX_FMT_MJPEG};
    for (int i = 0; i < 3; i++) {
        char name[5];
        fcc(all[i], name);
        if (f && *f && !strstr(f, name)) continue;
        if (all[i] == V4L2_PIX_FMT_MJPEG && !n_mjpeg) continue;
        fourccs[nfourcc++] = all[i];
    }
}

static void ensure_init(void) { pthread_once(&once, init); }

/* ------------------------------------------------------------------ the control file */
static int ctl_int(const char *text, const char *key, int *out) {
    size_t k = strlen(key);
    for (const char *p = text; p && *p; p = strchr(p, '\n') ? strchr(p, '\n') + 1 : NULL) {
        while (*p == ' ') p++;
        if (!strncmp(p, key, k) && p[k] == '=') {
            *out = atoi(p + k + 1);
            return 1;
        }
    }
    return 0;
}

/* Read the control file; called with mu held. */
static void refresh_control(void) {
    if (!ctl_path) return;
    char text[1024];
    int fd = real_open(ctl_path, O_RDONLY | O_CLOEXEC);
    ssize_t n = 0;
    if (fd >= 0) {
        n = real_read(fd, text, sizeof text - 1);
        real_close(fd);
    }
    if (n < 0) n = 0;
    text[n] = 0;
    int v = 0;
    int was = unplugged;
    unplugged = ctl_int(text, "unplugged", &v) && v;
    if (unplugged != was) {
        logf_(unplugged ? "unplug" : "replug");
        pthread_cond_broadcast(&cv);
        if (unplugged)  /* wake every poll/select on an open fd: it must see the error */
            for (int i = 0; i < MAX_FDS; i++)
                if (devs[i].fd >= 0) {
                    uint64_t one = 1;
                    ssize_t w = write(devs[i].fd, &one, sizeof one);
                    (void)w;
                }
    }
    if (strcmp(text, ctl_text) != 0) {  /* one-shot faults of a new text */
        memcpy(ctl_text, text, (size_t)n + 1);
        if (ctl_int(text, "stall_ms", &v) && v > 0) {
            stall_until_ns = now_ns() + (uint64_t)v * 1000000ull;
            logf_("stall %d ms", v);
        }
        if (ctl_int(text, "corrupt", &v)) corrupt_left = v;
        if (ctl_int(text, "short", &v)) short_left = v;
    }
}

/* ------------------------------------------------------------------ formats */
static int fourcc_offered(unsigned f) {
    for (unsigned i = 0; i < nfourcc; i++)
        if (fourccs[i] == f) return 1;
    return 0;
}

static const mode_t_ *nearest_mode(unsigned w, unsigned h) {
    const mode_t_ *best = &modes[0];
    long bestd = -1;
    for (unsigned i = 0; i < nmodes; i++) {
        long d = labs((long)modes[i].w - (long)w) + labs((long)modes[i].h - (long)h);
        if (bestd < 0 || d < bestd) { best = &modes[i]; bestd = d; }
    }
    return best;
}

static const mode_t_ *mode_of(unsigned w, unsigned h) {
    for (unsigned i = 0; i < nmodes; i++)
        if (modes[i].w == w && modes[i].h == h) return &modes[i];
    return NULL;
}

static size_t image_size(unsigned fourcc, unsigned w, unsigned h) {
    if (fourcc == V4L2_PIX_FMT_GREY) return (size_t)w * h;
    return (size_t)w * h * 2;  /* YUYV; MJPG at most that */
}

static void fill_pix(struct v4l2_pix_format *p, unsigned fourcc, unsigned w, unsigned h) {
    const mode_t_ *m = mode_of(w, h);
    memset(p, 0, sizeof *p);
    p->width = w;
    p->height = h;
    p->pixelformat = fourcc;
    p->field = m && m->interlaced ? V4L2_FIELD_INTERLACED : V4L2_FIELD_NONE;
    p->bytesperline = fourcc == V4L2_PIX_FMT_MJPEG ? 0 : (fourcc == V4L2_PIX_FMT_GREY ? w : 2 * w);
    p->sizeimage = (unsigned)image_size(fourcc, w, h);
    p->colorspace = h == 480 && w == 640 ? V4L2_COLORSPACE_SRGB : V4L2_COLORSPACE_SMPTE170M;
}

/* ------------------------------------------------------------------ frames */
static unsigned char src_px(size_t frame, unsigned x, unsigned y, unsigned w, unsigned h) {
    if (!nframes) return (unsigned char)((x / 8 + y / 8) & 1 ? 200 : 40);
    unsigned sx = (unsigned)((uint64_t)x * fw / w), sy = (unsigned)((uint64_t)y * fh / h);
    return frames[(frame % nframes) * fw * fh + (size_t)sy * fw + sx];
}

/* Fill buffer ``b`` of ``d`` with the next frame; returns bytesused and the source frame. */
static size_t render(dev_t_ *d, unsigned char *b, int corrupt, int shortbuf, uint64_t *srcidx) {
    const mode_t_ *m = mode_of(d->w, d->h);
    int il = m && m->interlaced;
    uint64_t f0 = frame_counter;
    frame_counter += il ? 2 : 1;
    *srcidx = f0;
    size_t full = image_size(d->fourcc, d->w, d->h);
    if (d->fourcc == V4L2_PIX_FMT_MJPEG) {
        size_t i = n_mjpeg ? (size_t)(f0 % n_mjpeg) : 0;
        size_t n = n_mjpeg ? mjpeg_size[i] : 0;
        if (n > d->buflen) n = d->buflen;
        if (n) memcpy(b, mjpeg + mjpeg_off[i], n);
        if (corrupt) for (size_t k = 0; k < n; k++) b[k] = (unsigned char)(k * 2654435761u >> 13);
        return shortbuf ? n / 2 : n;
    }
    unsigned bpp = d->fourcc == V4L2_PIX_FMT_GREY ? 1 : 2;
    for (unsigned y = 0; y < d->h; y++) {
        /* interlaced: the field sent first comes from f0, the other from f0 + 1 */
        int first_field = (y % 2 == 0) == (d->h != 480);
        size_t src = il && !first_field ? f0 + 1 : f0;
        unsigned char *row = b + (size_t)y * d->w * bpp;
        for (unsigned x = 0; x < d->w; x++) {
            unsigned char v = corrupt ? (unsigned char)((x * 31u + y * 17u) ^ (unsigned)f0)
                                      : src_px(src, x, y, d->w, d->h);
            if (bpp == 1) row[x] = v;
            else { row[2 * x] = v; row[2 * x + 1] = 128; }
        }
    }
    return shortbuf ? full / 2 : full;
}

static void produce_one(dev_t_ *d, uint64_t t_ns) {
    uint32_t seq = d->sequence++;
    if (d->nqueued == 0) {
        logf_("drop seq=%u (no buffer queued)", seq);
        frame_counter += (mode_of(d->w, d->h) && mode_of(d->w, d->h)->interlaced) ? 2 : 1;
        return;
    }
    unsigned idx = d->queue_order[0];
    memmove(d->queue_order, d->queue_order + 1, --d->nqueued * sizeof(unsigned));
    int corrupt = corrupt_left > 0, shortbuf = !corrupt && short_left > 0;
    if (corrupt) corrupt_left--;
    if (shortbuf) short_left--;
    uint64_t src;
    size_t used = render(d, d->mem + idx * d->bufstride, corrupt, shortbuf, &src);
    struct v4l2_buffer *b = &d->done[idx];
    memset(b, 0, sizeof *b);
    b->index = idx;
    b->type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    b->memory = V4L2_MEMORY_MMAP;
    b->bytesused = (unsigned)used;
    b->length = (unsigned)d->buflen;
    b->m.offset = (unsigned)(idx * d->bufstride);
    b->field = mode_of(d->w, d->h) && mode_of(d->w, d->h)->interlaced ? V4L2_FIELD_INTERLACED
                                                                        : V4L2_FIELD_NONE;
    b->sequence = seq;
    if (realtime_stamps) {
        struct timespec rt;
        clock_gettime(CLOCK_REALTIME, &rt);
        t_ns += (uint64_t)rt.tv_sec * 1000000000ull + (uint64_t)rt.tv_nsec - now_ns();
    }
    b->timestamp.tv_sec = (time_t)(t_ns / 1000000000ull);
    b->timestamp.tv_usec = (suseconds_t)(t_ns % 1000000000ull / 1000);
    b->flags = V4L2_BUF_FLAG_MAPPED | V4L2_BUF_FLAG_DONE |
               (realtime_stamps ? 0 : V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC) |
               V4L2_BUF_FLAG_TSTAMP_SRC_EOF | (corrupt ? V4L2_BUF_FLAG_ERROR : 0);
    d->state[idx] = 2;
    d->done_order[d->ndone++] = idx;
    logf_("frame seq=%u ts_us=%llu src=%llu bytes=%zu%s%s", seq,
          (unsigned long long)(t_ns / 1000), (unsigned long long)src, used,
          corrupt ? " corrupt" : "", shortbuf ? " short" : "");
    uint64_t one = 1;
    ssize_t w = write(d->fd, &one, sizeof one);
    (void)w;
    pthread_cond_broadcast(&cv);
}

static void *producer(void *arg) {
    dev_t_ *d = arg;
    pthread_mutex_lock(&mu);
    uint64_t period = (uint64_t)d->num * 1000000000ull / d->den;
    uint64_t next = now_ns() + period;
    while (!d->stop) {
        struct timespec ts = {(time_t)(next / 1000000000ull), (long)(next % 1000000000ull)};
        pthread_mutex_unlock(&mu);
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
        pthread_mutex_lock(&mu);
        if (d->stop) break;
        refresh_control();
        uint64_t t = next;
        next += period;
        uint64_t now = now_ns();
        if (next + 4 * period < now) next = now + period;  /* far behind (suspended): skip */
        if (unplugged || t < stall_until_ns) continue;
        produce_one(d, t);
    }
    pthread_mutex_unlock(&mu);
    return NULL;
}

/* ------------------------------------------------------------------ fd table */
static dev_t_ *find(int fd) {
    if (fd < 0 || !dev_path) return NULL;
    for (int i = 0; i < MAX_FDS; i++)
        if (devs[i].fd == fd) return &devs[i];
    return NULL;
}

static void free_buffers(dev_t_ *d) {
    if (d->mem) munmap(d->mem, d->nbufs * d->bufstride);
    if (d->memfd >= 0) real_close(d->memfd);
    d->mem = NULL;
    d->memfd = -1;
    d->nbufs = 0;
    d->ndone = d->nqueued = 0;
}

static void stream_off(dev_t_ *d) {  /* called with mu held */
    if (!d->streaming) return;
    d->stop = 1;
    pthread_cond_broadcast(&cv);
    pthread_mutex_unlock(&mu);
    pthread_join(d->thread, NULL);
    pthread_mutex_lock(&mu);
    d->streaming = 0;
    d->stop = 0;
    for (unsigned i = 0; i < d->nbufs; i++) d->state[i] = 0;
    d->ndone = d->nqueued = 0;
    uint64_t v;
    while (real_read(d->fd, &v, sizeof v) > 0) {}  /* drain the eventfd */
    logf_("streamoff");
}

static int open_dev(int flags) {
    pthread_mutex_lock(&mu);
    refresh_control();
    if (unplugged) {
        pthread_mutex_unlock(&mu);
        errno = ENODEV;
        return -1;
    }
    dev_t_ *d = NULL;
    for (int i = 0; i < MAX_FDS; i++)
        if (devs[i].fd < 0) { d = &devs[i]; break; }
    if (!d) {
        pthread_mutex_unlock(&mu);
        errno = EMFILE;
        return -1;
    }
    int efd = eventfd(0, EFD_SEMAPHORE | EFD_NONBLOCK | (flags & O_CLOEXEC ? EFD_CLOEXEC : 0));
    if (efd < 0) {
        pthread_mutex_unlock(&mu);
        return -1;
    }
    memset(d, 0, sizeof *d);
    d->fd = efd;
    d->memfd = -1;
    d->nonblock = (flags & O_NONBLOCK) != 0;
    const mode_t_ *m = nearest_mode(640, 480);
    d->fourcc = fourccs[0];
    d->w = m->w;
    d->h = m->h;
    d->num = m->num[0];
    d->den = m->den[0];
    logf_("open fd=%d", efd);
    pthread_mutex_unlock(&mu);
    return efd;
}

static int is_dev(const char *path) {
    ensure_init();
    if (!path) return 0;
    for (int i = 0; i < n_paths; i++)
        if (strcmp(path, dev_paths[i]) == 0) return 1;
    return 0;
}

#define OPEN_BODY(REAL, ...)                                        \
    int mode = 0;                                                   \
    if (flags & (O_CREAT | O_TMPFILE)) {                            \
        va_list ap;                                                 \
        va_start(ap, flags);                                        \
        mode = va_arg(ap, int);                                     \
        va_end(ap);                                                 \
    }                                                               \
    if (is_dev(path)) return open_dev(flags);                       \
    return REAL(__VA_ARGS__, flags, mode);

int open(const char *path, int flags, ...) { OPEN_BODY(real_open, path) }
int open64(const char *path, int flags, ...) { OPEN_BODY(real_open64, path) }
int openat(int dirfd, const char *path, int flags, ...) { OPEN_BODY(real_openat, dirfd, path) }
int openat64(int dirfd, const char *path, int flags, ...) { OPEN_BODY(real_openat64, dirfd, path) }
int __open_2(const char *path, int flags) { return open(path, flags); }
int __open64_2(const char *path, int flags) { return open64(path, flags); }

int close(int fd) {
    ensure_init();
    pthread_mutex_lock(&mu);
    dev_t_ *d = find(fd);
    if (d) {
        stream_off(d);
        free_buffers(d);
        d->fd = -1;
        logf_("close fd=%d", fd);
    }
    pthread_mutex_unlock(&mu);
    return real_close(fd);
}

/* ------------------------------------------------------------------ ioctls */
static int set_format(dev_t_ *d, struct v4l2_format *f, int apply) {
    if (f->type != V4L2_BUF_TYPE_VIDEO_CAPTURE) return EINVAL;
    if (apply && d->nbufs) return EBUSY;
    struct v4l2_pix_format *p = &f->fmt.pix;
    char a[5], g[5];
    unsigned asked_f = p->pixelformat, asked_w = p->width, asked_h = p->height;
    unsigned fourcc = fourcc_offered(p->pixelformat) ? p->pixelformat : fourccs[0];
    const mode_t_ *m = nearest_mode(p->width, p->height);
    fill_pix(p, fourcc, m->w, m->h);
    if (apply) {
        int changed = d->w != m->w || d->h != m->h;
        d->fourcc = fourcc;
        d->w = m->w;
        d->h = m->h;
        if (changed) { d->num = m->num[0]; d->den = m->den[0]; }
        logf_("s_fmt asked %s %ux%u got %s %ux%u", fcc(asked_f, a), asked_w, asked_h,
              fcc(fourcc, g), m->w, m->h);
    }
    return 0;
}

static double fabs_(double x) { return x < 0 ? -x : x; }

static int set_parm(dev_t_ *d, struct v4l2_streamparm *s, int apply) {
    if (s->type != V4L2_BUF_TYPE_VIDEO_CAPTURE) return EINVAL;
    const mode_t_ *m = mode_of(d->w, d->h);
    if (apply && m) {
        struct v4l2_fract *t = &s->parm.capture.timeperframe;
        double want = t->numerator && t->denominator ? (double)t->denominator / t->numerator : 0;
        unsigned best = 0;
        for (unsigned i = 1; i < m->nrates; i++) {
            double r = (double)m->den[i] / m->num[i], rb = (double)m->den[best] / m->num[best];
            if (fabs_(r - want) < fabs_(rb - want)) best = i;
        }
        logf_("s_parm asked %u/%u got %u/%u", t->numerator, t->denominator, m->num[best],
              m->den[best]);
        d->num = m->num[best];
        d->den = m->den[best];
    }
    memset(&s->parm, 0, sizeof s->parm);
    s->parm.capture.capability = V4L2_CAP_TIMEPERFRAME;
    s->parm.capture.timeperframe.numerator = d->num;
    s->parm.capture.timeperframe.denominator = d->den;
    s->parm.capture.readbuffers = min_bufs;
    return 0;
}

static int req_bufs(dev_t_ *d, struct v4l2_requestbuffers *r) {
    if (r->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || r->memory != V4L2_MEMORY_MMAP) return EINVAL;
    stream_off(d);
    free_buffers(d);
    if (r->count == 0) return 0;
    unsigned n = r->count < min_bufs ? min_bufs : r->count > MAX_BUFS ? MAX_BUFS : r->count;
    size_t page = (size_t)sysconf(_SC_PAGESIZE);
    d->buflen = image_size(d->fourcc, d->w, d->h);
    d->bufstride = (d->buflen + page - 1) / page * page;
    d->memfd = memfd_create("v4l2emu-buffers", MFD_CLOEXEC);
    if (d->memfd < 0) return ENOMEM;
    if (ftruncate(d->memfd, (off_t)(n * d->bufstride)) != 0) { free_buffers(d); return ENOMEM; }
    void *m = real_mmap(NULL, n * d->bufstride, PROT_READ | PROT_WRITE, MAP_SHARED, d->memfd, 0);
    if (m == MAP_FAILED) { free_buffers(d); return ENOMEM; }
    d->mem = m;
    d->nbufs = n;
    for (unsigned i = 0; i < n; i++) d->state[i] = 0;
    r->count = n;
    r->capabilities = V4L2_BUF_CAP_SUPPORTS_MMAP;
    logf_("reqbufs %u", n);
    return 0;
}

static void describe_buf(dev_t_ *d, struct v4l2_buffer *b, unsigned i) {
    if (d->state[i] == 2) { *b = d->done[i]; return; }
    memset(b, 0, sizeof *b);
    b->index = i;
    b->type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    b->memory = V4L2_MEMORY_MMAP;
    b->length = (unsigned)d->buflen;
    b->m.offset = (unsigned)(i * d->bufstride);
    b->flags = V4L2_BUF_FLAG_MAPPED | V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC |
               (d->state[i] == 1 ? V4L2_BUF_FLAG_QUEUED : 0);
}

static int dqbuf(dev_t_ *d, struct v4l2_buffer *b) {
    for (;;) {
        if (unplugged) return ENODEV;
        if (!d->streaming) return EINVAL;
        if (d->ndone) break;
        if (d->nonblock) return EAGAIN;
        pthread_cond_wait(&cv, &mu);
    }
    unsigned idx = d->done_order[0];
    memmove(d->done_order, d->done_order + 1, --d->ndone * sizeof(unsigned));
    uint64_t v;
    ssize_t r = real_read(d->fd, &v, sizeof v);
    (void)r;
    *b = d->done[idx];
    d->state[idx] = 0;
    logf_("dqbuf seq=%u ts_us=%llu at_us=%llu", b->sequence,
          (unsigned long long)b->timestamp.tv_sec * 1000000ull + b->timestamp.tv_usec,
          (unsigned long long)(now_ns() / 1000));
    return 0;
}

static int emu_ioctl(dev_t_ *d, unsigned long req, void *arg) {
    switch (req) {
    case VIDIOC_QUERYCAP: {
        struct v4l2_capability *c = arg;
        memset(c, 0, sizeof *c);
        snprintf((char *)c->driver, sizeof c->driver, "%s", driver_name);
        snprintf((char *)c->card, sizeof c->card, "%s", card_name);
        snprintf((char *)c->bus_info, sizeof c->bus_info, "usb-0000:00:14.0-2");
        c->version = 0x060100;
        c->device_caps = V4L2_CAP_VIDEO_CAPTURE | V4L2_CAP_STREAMING | V4L2_CAP_READWRITE;
        c->capabilities = c->device_caps | V4L2_CAP_DEVICE_CAPS;
        return 0;
    }
    case VIDIOC_ENUM_FMT: {
        struct v4l2_fmtdesc *f = arg;
        if (f->type != V4L2_BUF_TYPE_VIDEO_CAPTURE || f->index >= nfourcc) return EINVAL;
        unsigned idx = f->index;
        memset(f, 0, sizeof *f);
        f->index = idx;
        f->type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
        f->pixelformat = fourccs[idx];
        f->flags = fourccs[idx] == V4L2_PIX_FMT_MJPEG ? V4L2_FMT_FLAG_COMPRESSED : 0;
        snprintf((char *)f->description, sizeof f->description, "%s",
                 fourccs[idx] == V4L2_PIX_FMT_YUYV ? "YUYV 4:2:2"
                 : fourccs[idx] == V4L2_PIX_FMT_GREY ? "8-bit Greyscale" : "Motion-JPEG");
        return 0;
    }
    case VIDIOC_G_FMT: {
        struct v4l2_format *f = arg;
        if (f->type != V4L2_BUF_TYPE_VIDEO_CAPTURE) return EINVAL;
        fill_pix(&f->fmt.pix, d->fourcc, d->w, d->h);
        return 0;
    }
    case VIDIOC_S_FMT: return set_format(d, arg, 1);
    case VIDIOC_TRY_FMT: return set_format(d, arg, 0);
    case VIDIOC_ENUM_FRAMESIZES: {
        struct v4l2_frmsizeenum *s = arg;
        if (!fourcc_offered(s->pixel_format) || s->index >= nmodes) return EINVAL;
        s->type = V4L2_FRMSIZE_TYPE_DISCRETE;
        s->discrete.width = modes[s->index].w;
        s->discrete.height = modes[s->index].h;
        return 0;
    }
    case VIDIOC_ENUM_FRAMEINTERVALS: {
        struct v4l2_frmivalenum *v = arg;
        const mode_t_ *m = mode_of(v->width, v->height);
        if (!fourcc_offered(v->pixel_format) || !m || v->index >= m->nrates) return EINVAL;
        v->type = V4L2_FRMIVAL_TYPE_DISCRETE;
        v->discrete.numerator = m->num[v->index];
        v->discrete.denominator = m->den[v->index];
        return 0;
    }
    case VIDIOC_G_PARM: return set_parm(d, arg, 0);
    case VIDIOC_S_PARM: return set_parm(d, arg, 1);
    case VIDIOC_REQBUFS: return req_bufs(d, arg);
    case VIDIOC_QUERYBUF: {
        struct v4l2_buffer *b = arg;
        if (b->index >= d->nbufs) return EINVAL;
        describe_buf(d, b, b->index);
        return 0;
    }
    case VIDIOC_QBUF: {
        struct v4l2_buffer *b = arg;
        if (unplugged) return ENODEV;
        if (b->index >= d->nbufs || b->memory != V4L2_MEMORY_MMAP) return EINVAL;
        if (d->state[b->index] != 0) return EINVAL;
        d->state[b->index] = 1;
        d->queue_order[d->nqueued++] = b->index;
        describe_buf(d, b, b->index);
        return 0;
    }
    case VIDIOC_DQBUF: return dqbuf(d, arg);
    case VIDIOC_STREAMON:
        if (unplugged) return ENODEV;
        if (!d->nbufs) return EINVAL;
        if (!d->streaming) {
            for (int i = 0; i < MAX_FDS; i++)
                if (&devs[i] != d && devs[i].fd >= 0 && devs[i].streaming) return EBUSY;
            d->streaming = 1;
            d->stop = 0;
            if (pthread_create(&d->thread, NULL, producer, d) != 0) {
                d->streaming = 0;
                return ENOMEM;
            }
            char g[5];
            logf_("streamon %s %ux%u %u/%u buffers=%u", fcc(d->fourcc, g), d->w, d->h, d->num,
                  d->den, d->nbufs);
        }
        return 0;
    case VIDIOC_STREAMOFF:
        if (unplugged) { stream_off(d); return ENODEV; }
        stream_off(d);
        return 0;
    case VIDIOC_ENUMINPUT: {
        struct v4l2_input *in = arg;
        if (in->index != 0) return EINVAL;
        memset(in, 0, sizeof *in);
        snprintf((char *)in->name, sizeof in->name, "Composite");
        in->type = V4L2_INPUT_TYPE_CAMERA;
        in->std = V4L2_STD_PAL | V4L2_STD_NTSC;
        return 0;
    }
    case VIDIOC_G_INPUT: *(int *)arg = 0; return 0;
    case VIDIOC_S_INPUT: return *(int *)arg == 0 ? 0 : EINVAL;
    case VIDIOC_QUERYCTRL: {
        struct v4l2_queryctrl *q = arg;
        if (q->id < V4L2_CID_BRIGHTNESS || q->id > V4L2_CID_HUE) return EINVAL;
        unsigned id = q->id;
        memset(q, 0, sizeof *q);
        q->id = id;
        q->type = V4L2_CTRL_TYPE_INTEGER;
        snprintf((char *)q->name, sizeof q->name, "%s",
                 (const char *[]){"Brightness", "Contrast", "Saturation", "Hue"}[id - V4L2_CID_BRIGHTNESS]);
        q->minimum = id == V4L2_CID_HUE ? -128 : 0;
        q->maximum = id == V4L2_CID_HUE ? 127 : 255;
        q->step = 1;
        q->default_value = id == V4L2_CID_HUE ? 0 : 128;
        return 0;
    }
    case VIDIOC_G_CTRL:
    case VIDIOC_S_CTRL: {
        struct v4l2_control *c = arg;
        if (c->id < V4L2_CID_BRIGHTNESS || c->id > V4L2_CID_HUE) return EINVAL;
        int *slot = &controls[c->id - V4L2_CID_BRIGHTNESS];
        if (req == VIDIOC_S_CTRL) *slot = c->value; else c->value = *slot;
        return 0;
    }
    default:
        return ENOTTY;
    }
}

int ioctl(int fd, unsigned long req, ...) {
    va_list ap;
    va_start(ap, req);
    void *arg = va_arg(ap, void *);
    va_end(ap);
    ensure_init();
    pthread_mutex_lock(&mu);
    dev_t_ *d = find(fd);
    if (!d) {
        pthread_mutex_unlock(&mu);
        return real_ioctl(fd, req, arg);
    }
    int err = emu_ioctl(d, req, arg);
    pthread_mutex_unlock(&mu);
    if (err) { errno = err; return -1; }
    return 0;
}

/* ------------------------------------------------------------------ mmap, poll, select, read */
static void *emu_mmap(void *addr, size_t len, int prot, int flags, int fd, off_t off, int *mine) {
    pthread_mutex_lock(&mu);
    dev_t_ *d = find(fd);
    *mine = d != NULL;
    void *r = MAP_FAILED;
    if (d) {
        if (!d->nbufs || off < 0 || (size_t)off + len > d->nbufs * d->bufstride) errno = EINVAL;
        else r = real_mmap(addr, len, prot, flags, d->memfd, off);
    }
    pthread_mutex_unlock(&mu);
    return r;
}

void *mmap(void *addr, size_t len, int prot, int flags, int fd, off_t off) {
    ensure_init();
    int mine;
    void *r = emu_mmap(addr, len, prot, flags, fd, off, &mine);
    return mine ? r : real_mmap(addr, len, prot, flags, fd, off);
}

void *mmap64(void *addr, size_t len, int prot, int flags, int fd, off_t off) {
    ensure_init();
    int mine;
    void *r = emu_mmap(addr, len, prot, flags, fd, off, &mine);
    return mine ? r : real_mmap64(addr, len, prot, flags, fd, off);
}

int poll(struct pollfd *fds, nfds_t n, int timeout_ms) {
    ensure_init();
    int gone = 0, any = 0;
    pthread_mutex_lock(&mu);
    for (nfds_t i = 0; i < n; i++)
        if (find(fds[i].fd)) any = 1;
    if (any) refresh_control();
    gone = any && unplugged;
    int k = 0;
    if (gone)  /* a real node gone: POLLERR at once */
        for (nfds_t i = 0; i < n; i++) {
            fds[i].revents = find(fds[i].fd) ? (POLLERR | POLLHUP) : 0;
            k += fds[i].revents != 0;
        }
    pthread_mutex_unlock(&mu);
    if (!any) return real_poll(fds, n, timeout_ms);
    if (gone) return k;
    int r = real_poll(fds, n, timeout_ms);
    if (r <= 0) return r;
    pthread_mutex_lock(&mu);
    for (nfds_t i = 0; i < n; i++)
        if (find(fds[i].fd)) {
            if (unplugged) fds[i].revents = POLLERR | POLLHUP;
            else if (fds[i].revents & POLLIN) fds[i].revents |= fds[i].events & POLLRDNORM;
        }
    pthread_mutex_unlock(&mu);
    return r;
}

int select(int nfds, fd_set *rd, fd_set *wr, fd_set *ex, struct timeval *tv) {
    ensure_init();
    int any = 0;
    pthread_mutex_lock(&mu);
    for (int i = 0; i < MAX_FDS; i++)
        if (devs[i].fd >= 0 && devs[i].fd < nfds && rd && FD_ISSET(devs[i].fd, rd)) any = 1;
    if (any) refresh_control();
    int gone = any && unplugged;
    pthread_mutex_unlock(&mu);
    if (gone) { /* readable at once: the next ioctl says ENODEV */
        if (wr) FD_ZERO(wr);
        if (ex) FD_ZERO(ex);
        return 1;
    }
    return real_select(nfds, rd, wr, ex, tv);  /* the eventfd is readable when a frame waits */
}

ssize_t read(int fd, void *buf, size_t count) {
    ensure_init();
    pthread_mutex_lock(&mu);
    dev_t_ *d = find(fd);
    if (!d) {
        pthread_mutex_unlock(&mu);
        return real_read(fd, buf, count);
    }
    /* read() I/O: one frame per call, paced at the negotiated rate */
    ssize_t r = -1;
    if (unplugged) errno = ENODEV;
    else if (d->streaming || d->nbufs) errno = EBUSY;
    else {
        uint64_t period = (uint64_t)d->num * 1000000000ull / d->den, now = now_ns();
        if (!d->read_next_ns) d->read_next_ns = now;
        if (d->read_next_ns > now && d->nonblock) errno = EAGAIN;
        else {
            uint64_t t = d->read_next_ns;
            pthread_mutex_unlock(&mu);
            struct timespec ts = {(time_t)(t / 1000000000ull), (long)(t % 1000000000ull)};
            clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL);
            pthread_mutex_lock(&mu);
            d->read_next_ns = t + period;
            size_t need = image_size(d->fourcc, d->w, d->h);
            unsigned char *tmp = malloc(need);
            uint64_t src;
            size_t used = tmp ? render(d, tmp, 0, 0, &src) : 0;
            if (!tmp) errno = ENOMEM;
            else {
                r = (ssize_t)(used < count ? used : count);
                memcpy(buf, tmp, (size_t)r);
                free(tmp);
            }
        }
    }
    pthread_mutex_unlock(&mu);
    return r;
}

/* A forked child has none of the producer threads: it forgets the parent's devices (their
 * fds stay open in it as plain eventfds). */
static void after_fork_child(void) {
    pthread_mutex_init(&mu, NULL);
    pthread_cond_init(&cv, NULL);
    for (int i = 0; i < MAX_FDS; i++) devs[i].fd = -1;
}

__attribute__((constructor)) static void v4l2emu_load(void) {
    ensure_init();
    pthread_atfork(NULL, NULL, after_fork_child);
}
