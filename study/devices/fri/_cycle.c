/* The FRI 1.x remote's cycle in a native thread: receive, check, answer, hand over.
 *
 * study.devices.fri.native wraps this module; the Python remote (study.devices.fri.remote.FriRemote) is
 * the reference it is tested against, answer for answer.  While a recording hand-guides the arm
 * (FriIntent.GRAVITY_COMPENSATION) or watches it (MONITOR), every answer depends only on the measurement
 * it answers, so the whole cycle can run here, outside the interpreter and without the GIL: the 1 ms
 * answer no longer waits for a Python thread, a garbage collection or the switch interval.
 *
 * One thread per Cycle object:
 *   poll(socket, stop eventfd) -> recvfrom every queued datagram (a 2048-byte scratch buffer, as the
 *   Python remote's) -> each checked as FriRemote._accept / _accept_first do (size, header, the values
 *   codec.measurement_problem rejects, the KRC's address lock, stale and missing sequence numbers) and
 *   the fresh ones copied into the next slots of a ring -> the newest answered (FriRemote._encode_answer's
 *   bytes) -> the slots published to the consumer.
 * The thread never takes a lock the consumer could hold: the ring, the notes and the counts are
 * single-producer single-consumer structures on atomic indices (the counts behind a sequence lock), and
 * each side wakes the other through an eventfd only when it waits, so a consumer preempted by other work
 * cannot hold up an answer.
 * The consumer (FriSource.read, in a Python thread) takes the published slots with drain().  The ring
 * never overwrites: when it is full the thread waits for the consumer before it receives again (the
 * KRC then sees late answers, which its quality reports), so nothing received is lost.
 *
 * CPU per cycle (CLOCK_THREAD_CPUTIME_ID, the clock of time.thread_time_ns) goes into the caller's
 * int64 rings: answer = socket readable -> answer sent; loop = socket readable -> slots published.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>

#include <arpa/inet.h>
#include <errno.h>
#include <math.h>
#include <netinet/in.h>
#include <poll.h>
#include <pthread.h>
#include <stdint.h>
#include <string.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <sys/syscall.h>
#include <time.h>
#include <unistd.h>

#define MSR_SIZE 916
#define CMD_SIZE 376
#define MSR_ID 0x2006
#define CMD_ID 0x1005
#define RX_BYTES 2048
#define N_NOTES 64
#define N_FOREIGN_SEEN 16
#define F32_OVERFLOW 3.4028235677973366e38
#define MAX_SAMPLE_TIME_S (0.1 + 1e-6)
#define FLAGS_JNTPOS 0x1u
#define FLAGS_IMPEDANCE 0x31u /* JNTPOS | JNTSTIFF | JNTDAMP */
#define GRAVITY_COMP_DAMPING 0.7f
#define STATE_CMD 2
#define QUALITY_OK 2

enum { INTENT_MONITOR = 0, INTENT_GRAVITY = 1 };
enum { NOTE_FOREIGN = 1, NOTE_BAD = 2, NOTE_SEND = 3 };
enum { ERR_NONE = 0, ERR_OVERFLOW = 1, ERR_OS = 2 };

typedef struct {
    int64_t n_received, n_fresh, n_answered, n_commanded, n_stale_dropped, n_bad_packets, n_foreign, n_missing,
        n_backlog, n_answer, n_loop;
    int64_t locked, krc_ip, krc_port; /* the KRC locked onto (copied from the Cycle when published) */
} Counts;

typedef struct {
    int kind;
    uint32_t ip;  /* host order */
    uint16_t port;
    int value;    /* errno of a failed send, the length of a bad datagram */
    unsigned char data[RX_BYTES];
} Note;

typedef struct {
    unsigned char data[MSR_SIZE];
    int64_t frame;
    double host_time_s;
} Slot;

typedef struct {
    PyObject_HEAD
    /* settings (fixed while the thread runs) */
    int fd, intent, scheme_index, request_index, scheme_jimp, request_start, request_stop, min_start_quality;
    int host_filter;
    uint32_t host_ip;
    /* where the recording stops reading, the thread stops answering, as the Python loop stops exchanging:
     * after a measurement with $FRI_TO_INT[end_index + 1] == end_value (end_index -1: none), or (guarding)
     * one outside CMD or below quality OK */
    int end_index, end_value, guarding;
    int ended;
    int64_t slice_ns; /* the EEVDF slice asked for under the fair scheduler (0: the default) ... */
    int slice_set;    /* ... and whether the kernel took it */
    /* the link's state, the thread's own while it runs */
    int locked;
    uint32_t krc_ip;
    uint16_t krc_port;
    int have_last_seq;
    uint16_t last_seq, send_seq;
    int64_t frame;
    int have_last_pos;
    double last_pos[7];
    int have_min_quality;
    int min_quality;
    uint32_t foreign_ip[N_FOREIGN_SEEN];
    uint16_t foreign_port[N_FOREIGN_SEEN];
    int n_foreign_seen;
    Counts c;
    unsigned char rx[RX_BYTES], tx[CMD_SIZE];
    /* CPU rings (the caller's numpy arrays, held while running) */
    Py_buffer answer_buf, loop_buf;
    int have_bufs;
    int64_t mask;
    /* what the consumer sees: written by one side, read by the other through atomics */
    Slot *slots;
    int64_t capacity, w, r;  /* slots [r, w) are published and not yet taken (w: the thread's, r: the consumer's) */
    int64_t generation;      /* publishes so far ... */
    int64_t seen_generation; /* ... and as far as the last drain saw (the consumer's): a drain returns at a newer one */
    Counts published;        /* a copy of c at the last publish, behind counts_seq (odd while it is written) */
    int64_t counts_seq;
    Note notes[N_NOTES];
    int64_t nw, nr;          /* notes [nr, nw) not yet taken */
    int64_t n_notes_lost;
    int consumer_waiting, producer_waiting;
    int stop, running, error, error_errno, error_reported;
    pthread_t thread;
    int stop_fd, data_fd, space_fd; /* eventfds: stop the thread; data for the consumer; space for the thread */
} Cycle;

static int64_t thread_cpu_ns(void) {
    struct timespec t;
    clock_gettime(CLOCK_THREAD_CPUTIME_ID, &t);
    return (int64_t)t.tv_sec * 1000000000LL + t.tv_nsec;
}

static double monotonic_s(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + (double)t.tv_nsec * 1e-9;
}

static uint16_t rd16(const unsigned char *p) { uint16_t v; memcpy(&v, p, 2); return v; }
static uint32_t rd32(const unsigned char *p) { uint32_t v; memcpy(&v, p, 4); return v; }
static float rdf(const unsigned char *p) { float v; memcpy(&v, p, 4); return v; }
static void wr16(unsigned char *p, uint16_t v) { memcpy(p, &v, 2); }
static void wr32(unsigned char *p, uint32_t v) { memcpy(p, &v, 4); }
static void wrf(unsigned char *p, float v) { memcpy(p, &v, 4); }
static int signed16(uint16_t v) { return v == 0xFFFF ? -1 : (int)v; }

#define LOAD(x) __atomic_load_n(&(x), __ATOMIC_SEQ_CST)
#define STORE(x, v) __atomic_store_n(&(x), (v), __ATOMIC_SEQ_CST)

static void wake(int fd) {
    uint64_t one = 1;
    ssize_t ignored = write(fd, &one, sizeof one);
    (void)ignored;
}

static void clear(int fd) {
    uint64_t value;
    ssize_t ignored = read(fd, &value, sizeof value); /* non-blocking: nothing to clear is fine */
    (void)ignored;
}

/* the thread's side of the notes ring (a full ring drops the note; the counts still count it) */
static void add_note(Cycle *s, int kind, uint32_t ip, uint16_t port, int value, const unsigned char *data, size_t n) {
    int64_t nw = s->nw;
    if (nw - LOAD(s->nr) >= N_NOTES) {
        s->n_notes_lost++;
        return;
    }
    Note *note = &s->notes[nw % N_NOTES];
    note->kind = kind;
    note->ip = ip;
    note->port = port;
    note->value = value;
    if (data != NULL)
        memcpy(note->data, data, n);
    STORE(s->nw, nw + 1);
}

/* codec.unpack_msr's checks and codec.measurement_problem: 1 if the datagram can be a KRC's measurement */
static int plausible(const unsigned char *d, ssize_t n) {
    if (n != MSR_SIZE || rd16(d + 4) != MSR_SIZE || rd16(d + 6) != MSR_ID)
        return 0;
    int state = signed16(rd16(d + 144)), quality = signed16(rd16(d + 146));
    unsigned control = rd16(d + 182);
    if (state < -1 || state > 2 || quality < -1 || quality > 3 || control > 3)
        return 0;
    if (!isfinite(rdf(d + 140)))
        return 0;
    double sample = (double)rdf(d + 148);
    return sample > 0.0 && sample <= MAX_SAMPLE_TIME_S;
}

/* FriRemote._foreign: count, and note a new sender (the first 16) for the consumer's warning */
static void foreign(Cycle *s, uint32_t ip, uint16_t port) {
    s->c.n_foreign++;
    for (int i = 0; i < s->n_foreign_seen; i++)
        if (s->foreign_ip[i] == ip && s->foreign_port[i] == port)
            return;
    if (s->n_foreign_seen >= N_FOREIGN_SEEN)
        return;
    s->foreign_ip[s->n_foreign_seen] = ip;
    s->foreign_port[s->n_foreign_seen++] = port;
    add_note(s, NOTE_FOREIGN, ip, port, 0, NULL, 0);
}

/* FriRemote._accept: 1 for a fresh measurement (the frame number moved on), 0 for a bad or stale one */
static int accept_msr(Cycle *s, ssize_t n, uint32_t ip, uint16_t port) {
    if (!plausible(s->rx, n)) {
        s->c.n_bad_packets++;
        if (s->c.n_bad_packets == 1) /* the Python remote warns about the first, in its words */
            add_note(s, NOTE_BAD, ip, port, (int)n, s->rx, (size_t)n);
        return 0;
    }
    uint16_t seq = rd16(s->rx);
    if (s->have_last_seq) {
        unsigned step = (unsigned)(uint16_t)(seq - s->last_seq);
        if (!(0 < step && step < 0x8000)) {
            s->c.n_stale_dropped++;
            return 0;
        }
        s->c.n_missing += step - 1;
        s->frame += step;
    } else {
        s->frame = seq;
    }
    s->have_last_seq = 1;
    s->last_seq = seq;
    return 1;
}

/* FriRemote._encode_answer for MONITOR and GRAVITY_COMPENSATION; -1 for a joint position too large for float32 */
static int encode(Cycle *s, const unsigned char *m) {
    unsigned char *tx = s->tx;
    s->send_seq = (uint16_t)(s->send_seq + 1);
    wr16(tx, s->send_seq);
    wr16(tx + 2, rd16(m));
    /* $FRI_TO_REA echoed through float64, as pack_cmd does: a signalling NaN comes back quiet */
    for (int i = 0; i < 16; i++) {
        uint32_t bits = rd32(m + 8 + 4 * i);
        if ((bits & 0x7F800000u) == 0x7F800000u && (bits & 0x007FFFFFu))
            bits |= 0x00400000u;
        wr32(tx + 8 + 4 * i, bits);
    }
    memcpy(tx + 72, m + 72, 64 + 2); /* $FRI_TO_INT and $FRI_TO_BOOL */
    int state = signed16(rd16(m + 144)), quality = signed16(rd16(m + 146));
    int commanding = state == STATE_CMD && quality >= QUALITY_OK;
    int request = s->request_start, scheme = -1, gravity = 0;
    uint32_t flags = FLAGS_JNTPOS;
    double q[7];
    int have_q = 0;
    if (state != STATE_CMD && quality < s->min_start_quality)
        request = s->request_stop;
    if (s->intent == INTENT_GRAVITY) {
        scheme = s->scheme_jimp;
        flags = FLAGS_IMPEDANCE;
        gravity = 1;
        if (state == STATE_CMD) {
            for (int j = 0; j < 7; j++)
                q[j] = (double)rdf(m + 216 + 4 * j);
            have_q = 1;
            if (commanding)
                s->c.n_commanded++;
        }
    } else {
        request = s->request_stop;
    }
    if (!have_q) /* mirror cmdJntPos + cmdJntPosFriOffset, added in float64 */
        for (int j = 0; j < 7; j++)
            q[j] = (double)rdf(m + 292 + 4 * j) + (double)rdf(m + 320 + 4 * j);
    int finite = 1, large = 0;
    for (int j = 0; j < 7; j++) {
        if (!isfinite(q[j]))
            finite = 0;
        else if (q[j] >= F32_OVERFLOW || q[j] <= -F32_OVERFLOW)
            large = 1;
    }
    if (finite) {
        if (large)
            return -1;
        memcpy(s->last_pos, q, sizeof q);
        s->have_last_pos = 1;
    } else if (s->have_last_pos) {
        memcpy(q, s->last_pos, sizeof q);
    } else {
        memset(q, 0, sizeof q);
        flags &= ~FLAGS_JNTPOS;
    }
    if (scheme >= 0)
        wr32(tx + 72 + 4 * (s->scheme_index - 1), (uint32_t)scheme);
    wr32(tx + 72 + 4 * (s->request_index - 1), (uint32_t)request);
    wr32(tx + 140, flags);
    for (int j = 0; j < 7; j++) {
        wrf(tx + 144 + 4 * j, (float)q[j]);
        wrf(tx + 272 + 4 * j, 0.0f);
        wrf(tx + 300 + 4 * j, gravity ? GRAVITY_COMP_DAMPING : 0.0f);
    }
    return 0;
}

/* wait until slot index `need` is free (the consumer took older ones); 0 when asked to stop */
static int wait_space(Cycle *s, int64_t need) {
    struct pollfd pf[2] = {{s->space_fd, POLLIN, 0}, {s->stop_fd, POLLIN, 0}};
    int ok = 1;
    for (;;) {
        STORE(s->producer_waiting, 1); /* before the check: the consumer's r then wakes us */
        if (need - LOAD(s->r) < s->capacity)
            break;
        if (poll(pf, 2, -1) > 0 && pf[1].revents) {
            ok = 0;
            break;
        }
        clear(s->space_fd);
    }
    STORE(s->producer_waiting, 0);
    return ok;
}

static void fail(Cycle *s, int error, int error_errno) {
    s->error_errno = error_errno;
    STORE(s->error, error);
}

/* the counts for the consumer (a sequence lock: it retries a copy made while this one was written) */
static void copy_counts(Cycle *s) {
    s->c.locked = s->locked;
    s->c.krc_ip = s->krc_ip;
    s->c.krc_port = s->krc_port;
    __atomic_add_fetch(&s->counts_seq, 1, __ATOMIC_SEQ_CST);
    __atomic_thread_fence(__ATOMIC_RELEASE);
    s->published = s->c;
    __atomic_thread_fence(__ATOMIC_RELEASE);
    __atomic_add_fetch(&s->counts_seq, 1, __ATOMIC_SEQ_CST);
}

static Counts read_counts(Cycle *s) {
    Counts out;
    int64_t before, after;
    do {
        before = LOAD(s->counts_seq);
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        out = s->published;
        __atomic_thread_fence(__ATOMIC_ACQUIRE);
        after = LOAD(s->counts_seq);
    } while (before != after || (before & 1));
    return out;
}

/* hand the slots up to w and the counts to the consumer, waking it if it waits */
static void publish(Cycle *s, int64_t w) {
    copy_counts(s);
    STORE(s->w, w);
    __atomic_add_fetch(&s->generation, 1, __ATOMIC_SEQ_CST);
    if (LOAD(s->consumer_waiting)) /* (it set the flag before its last check: no wake-up is lost) */
        wake(s->data_fd);
}

/* sched_attr of sched_setattr(2) */
struct sched_attr_v1 {
    uint32_t size, sched_policy;
    uint64_t sched_flags;
    int32_t sched_nice;
    uint32_t sched_priority;
    uint64_t sched_runtime, sched_deadline, sched_period;
};

/* Under the fair scheduler (not SCHED_FIFO) ask EEVDF for a short slice: the cycle runs some
 * microseconds per millisecond, and a slice that short lets its wake-up preempt a CPU-bound task
 * rather than wait for that task's slice to end (Linux >= 6.12; no privilege needed; clamped to
 * 0.1-100 ms by the kernel).  1 if set; 0 under a real-time policy, where it does not apply, or where
 * the kernel refuses it (the cycle then runs with the default slice). */
static int short_slice(uint64_t slice_ns) {
    struct sched_attr_v1 a;
    memset(&a, 0, sizeof a);
    if (slice_ns == 0 || syscall(SYS_sched_getattr, 0, &a, sizeof a, 0) != 0 || a.sched_policy != 0 /* SCHED_OTHER */)
        return 0;
    a.size = sizeof a;
    a.sched_flags = 0;
    a.sched_runtime = slice_ns;
    return syscall(SYS_sched_setattr, 0, &a, 0) == 0;
}

static void *run(void *arg) {
    Cycle *s = (Cycle *)arg;
    STORE(s->slice_set, short_slice(s->slice_ns));
    struct pollfd pf[2] = {{s->fd, POLLIN, 0}, {s->stop_fd, POLLIN, 0}};
    int64_t *answer_ns = (int64_t *)s->answer_buf.buf, *loop_ns = (int64_t *)s->loop_buf.buf;
    int64_t w = s->w; /* the next slot this thread fills (== s->w between cycles) */
    for (;;) {
        int r = poll(pf, 2, -1);
        if (r < 0) {
            if (errno == EINTR)
                continue;
            fail(s, ERR_OS, errno);
            break;
        }
        if (pf[1].revents)
            break;
        if (pf[0].revents & POLLNVAL) { /* the socket was closed under the thread */
            fail(s, ERR_OS, EBADF);
            break;
        }
        int64_t wake_ns = thread_cpu_ns();
        double now = monotonic_s();
        int64_t n_new = 0;
        for (;;) {
            if (w - LOAD(s->r) >= s->capacity) { /* the ring is full */
                if (n_new > 0)
                    break; /* answer and publish what this wake took first, then wait on the next wake */
                if (!wait_space(s, w + 1))
                    goto out;
            }
            struct sockaddr_in from;
            socklen_t fl = sizeof from;
            ssize_t n = recvfrom(s->fd, s->rx, RX_BYTES, MSG_DONTWAIT, (struct sockaddr *)&from, &fl);
            if (n < 0)
                break; /* nothing queued, or an error such as an ICMP one surfacing: the Python remote's break */
            s->c.n_received++;
            uint32_t ip = ntohl(from.sin_addr.s_addr);
            uint16_t port = ntohs(from.sin_port);
            int fresh = 0;
            if (s->locked && ip == s->krc_ip && port == s->krc_port) {
                fresh = accept_msr(s, n, ip, port);
            } else if (s->locked || (s->host_filter && ip != s->host_ip)) {
                foreign(s, ip, port);
            } else if (accept_msr(s, n, ip, port)) {
                s->locked = 1;
                s->krc_ip = ip;
                s->krc_port = port;
                fresh = 1;
            }
            if (fresh) { /* (there is a free slot: checked before receiving) */
                Slot *slot = &s->slots[w & (s->capacity - 1)];
                memcpy(slot->data, s->rx, MSR_SIZE);
                slot->frame = s->frame;
                slot->host_time_s = now;
                w++;
                n_new++;
            }
            struct pollfd one = {s->fd, POLLIN, 0};
            if (poll(&one, 1, 0) <= 0)
                break;
        }
        if (n_new == 0) {
            publish(s, w);
            continue;
        }
        int end = 0;
        for (int64_t i = w - n_new; i < w && !end; i++) {
            const unsigned char *m = s->slots[i & (s->capacity - 1)].data;
            if (s->end_index >= 0 && (int32_t)rd32(m + 72 + 4 * s->end_index) == s->end_value)
                end = 1;
            if (s->guarding && !(signed16(rd16(m + 144)) == STATE_CMD && signed16(rd16(m + 146)) >= QUALITY_OK))
                end = 1;
        }
        s->c.n_fresh += n_new;
        s->c.n_backlog += n_new - 1;
        const unsigned char *newest = s->slots[(w - 1) & (s->capacity - 1)].data;
        if (encode(s, newest) < 0) { /* FriRemote raises before answering; that wake's measurements are not handed on */
            fail(s, ERR_OVERFLOW, 0);
            break;
        }
        struct sockaddr_in to = {0};
        to.sin_family = AF_INET;
        to.sin_addr.s_addr = htonl(s->krc_ip);
        to.sin_port = htons(s->krc_port);
        int sent = sendto(s->fd, s->tx, CMD_SIZE, 0, (struct sockaddr *)&to, sizeof to) == CMD_SIZE;
        int send_errno = errno;
        if (sent)
            s->c.n_answered++;
        answer_ns[s->c.n_answer++ & s->mask] = thread_cpu_ns() - wake_ns;
        int quality = signed16(rd16(newest + 146));
        if (!s->have_min_quality || quality < s->min_quality) {
            s->have_min_quality = 1;
            s->min_quality = quality;
        }
        if (!sent)
            add_note(s, NOTE_SEND, s->krc_ip, s->krc_port, send_errno, NULL, 0);
        publish(s, w);
        loop_ns[s->c.n_loop++ & s->mask] = thread_cpu_ns() - wake_ns;
        if (end) {
            STORE(s->ended, 1);
            break;
        }
    }
out:
    copy_counts(s);
    STORE(s->running, 0);
    wake(s->data_fd);
    return NULL;
}

/* --- the Python type ---------------------------------------------------------------------------- */

static const char *COUNT_NAMES[] = {"n_received", "n_fresh", "n_answered", "n_commanded", "n_stale_dropped",
                                    "n_bad_packets", "n_foreign", "n_missing", "n_backlog", "n_answer", "n_loop",
                                    "locked", "krc_ip", "krc_port"};
#define N_COUNTS 14

static int64_t *count_field(Counts *c, int i) { return &((int64_t *)c)[i]; }

static int get_i64(PyObject *d, const char *key, int64_t *out) {
    PyObject *v = PyDict_GetItemString(d, key);
    if (v == NULL) {
        PyErr_Format(PyExc_KeyError, "native FRI cycle: state has no %s", key);
        return -1;
    }
    long long x = PyLong_AsLongLong(v);
    if (x == -1 && PyErr_Occurred())
        return -1;
    *out = x;
    return 0;
}

static int get_int(PyObject *d, const char *key, int *out) {
    int64_t x;
    if (get_i64(d, key, &x) < 0)
        return -1;
    *out = (int)x;
    return 0;
}

static void release_bufs(Cycle *s) {
    if (s->have_bufs) {
        PyBuffer_Release(&s->answer_buf);
        PyBuffer_Release(&s->loop_buf);
        s->have_bufs = 0;
    }
}

static void join(Cycle *s) {
    if (!s->running && s->thread == 0)
        return;
    STORE(s->stop, 1);
    wake(s->stop_fd);
    Py_BEGIN_ALLOW_THREADS
    pthread_join(s->thread, NULL);
    Py_END_ALLOW_THREADS
    s->thread = 0;
    clear(s->stop_fd);
    clear(s->data_fd);
    clear(s->space_fd);
}

static PyObject *Cycle_start(Cycle *s, PyObject *args) {
    PyObject *st, *answer, *loop;
    if (!PyArg_ParseTuple(args, "O!OO", &PyDict_Type, &st, &answer, &loop))
        return NULL;
    if (s->thread != 0) {
        PyErr_SetString(PyExc_RuntimeError, "native FRI cycle: already running");
        return NULL;
    }
    int64_t last_seq, send_seq, krc_ip, krc_port, host_ip, ring;
    if (get_int(st, "fd", &s->fd) < 0 || get_int(st, "intent", &s->intent) < 0 ||
        get_int(st, "scheme_index", &s->scheme_index) < 0 || get_int(st, "request_index", &s->request_index) < 0 ||
        get_int(st, "scheme_joint_impedance", &s->scheme_jimp) < 0 ||
        get_int(st, "request_start", &s->request_start) < 0 || get_int(st, "request_stop", &s->request_stop) < 0 ||
        get_int(st, "min_start_quality", &s->min_start_quality) < 0 ||
        get_int(st, "host_filter", &s->host_filter) < 0 || get_i64(st, "host_ip", &host_ip) < 0 ||
        get_int(st, "locked", &s->locked) < 0 || get_i64(st, "krc_ip", &krc_ip) < 0 ||
        get_i64(st, "krc_port", &krc_port) < 0 || get_int(st, "have_last_seq", &s->have_last_seq) < 0 ||
        get_i64(st, "last_seq", &last_seq) < 0 || get_i64(st, "send_seq", &send_seq) < 0 ||
        get_i64(st, "frame", &s->frame) < 0 || get_int(st, "have_min_quality", &s->have_min_quality) < 0 ||
        get_int(st, "min_quality", &s->min_quality) < 0 || get_i64(st, "ring_slots", &ring) < 0 ||
        get_int(st, "end_index", &s->end_index) < 0 || get_int(st, "end_value", &s->end_value) < 0 ||
        get_int(st, "guarding", &s->guarding) < 0 || get_i64(st, "slice_ns", &s->slice_ns) < 0)
        return NULL;
    if (s->scheme_index < 1 || s->scheme_index > 16 || s->request_index < 1 || s->request_index > 16 ||
        s->end_index < -1 || s->end_index > 15 ||
        ring < 1 || (ring & (ring - 1))) {
        PyErr_SetString(PyExc_ValueError, "native FRI cycle: an index outside 1-16 or a ring size not a power of two");
        return NULL;
    }
    s->host_ip = (uint32_t)host_ip;
    s->krc_ip = (uint32_t)krc_ip;
    s->krc_port = (uint16_t)krc_port;
    s->last_seq = (uint16_t)last_seq;
    s->send_seq = (uint16_t)send_seq;
    for (int i = 0; i < N_COUNTS; i++)
        if (get_i64(st, COUNT_NAMES[i], count_field(&s->c, i)) < 0)
            return NULL;
    PyObject *pos = PyDict_GetItemString(st, "last_pos");
    s->have_last_pos = pos != NULL && pos != Py_None;
    if (s->have_last_pos) {
        PyObject *seq = PySequence_Fast(pos, "native FRI cycle: last_pos is not a sequence");
        if (seq == NULL)
            return NULL;
        if (PySequence_Fast_GET_SIZE(seq) != 7) {
            Py_DECREF(seq);
            PyErr_SetString(PyExc_ValueError, "native FRI cycle: last_pos needs 7 values");
            return NULL;
        }
        for (int j = 0; j < 7; j++)
            s->last_pos[j] = PyFloat_AsDouble(PySequence_Fast_GET_ITEM(seq, j));
        Py_DECREF(seq);
        if (PyErr_Occurred())
            return NULL;
    }
    PyObject *seen = PyDict_GetItemString(st, "foreign_seen");
    s->n_foreign_seen = 0;
    if (seen != NULL) {
        PyObject *seq = PySequence_Fast(seen, "native FRI cycle: foreign_seen is not a sequence");
        if (seq == NULL)
            return NULL;
        for (Py_ssize_t i = 0; i < PySequence_Fast_GET_SIZE(seq) && s->n_foreign_seen < N_FOREIGN_SEEN; i++) {
            unsigned long ip;
            unsigned int port;
            if (!PyArg_ParseTuple(PySequence_Fast_GET_ITEM(seq, i), "kI", &ip, &port)) {
                Py_DECREF(seq);
                return NULL;
            }
            s->foreign_ip[s->n_foreign_seen] = (uint32_t)ip;
            s->foreign_port[s->n_foreign_seen++] = (uint16_t)port;
        }
        Py_DECREF(seq);
    }
    if (PyObject_GetBuffer(answer, &s->answer_buf, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0)
        return NULL;
    if (PyObject_GetBuffer(loop, &s->loop_buf, PyBUF_WRITABLE | PyBUF_C_CONTIGUOUS) < 0) {
        PyBuffer_Release(&s->answer_buf);
        return NULL;
    }
    s->have_bufs = 1;
    int64_t cap = s->answer_buf.len / 8;
    if (cap < 1 || (cap & (cap - 1)) || s->loop_buf.len != s->answer_buf.len) {
        release_bufs(s);
        PyErr_SetString(PyExc_ValueError, "native FRI cycle: the CPU rings must be two int64 arrays of a power-of-two length");
        return NULL;
    }
    s->mask = cap - 1;
    if (s->slots == NULL || s->capacity != ring) {
        PyMem_RawFree(s->slots);
        s->slots = PyMem_RawMalloc((size_t)ring * sizeof(Slot));
        if (s->slots == NULL) {
            release_bufs(s);
            return PyErr_NoMemory();
        }
        s->capacity = ring;
    }
    memset(s->tx, 0, CMD_SIZE);
    wr16(s->tx + 4, CMD_SIZE);
    wr16(s->tx + 6, CMD_ID);
    s->w = s->r = 0;
    s->generation = s->seen_generation = s->counts_seq = 0;
    s->nw = s->nr = 0;
    s->n_notes_lost = 0;
    s->stop = s->error = s->error_errno = s->error_reported = s->ended = s->slice_set = 0;
    copy_counts(s);
    s->running = 1;
    int rc = pthread_create(&s->thread, NULL, run, s); /* inherits the caller's policy (SCHED_FIFO if set) */
    if (rc != 0) {
        s->running = 0;
        s->thread = 0;
        release_bufs(s);
        errno = rc;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    Py_RETURN_NONE;
}

static PyObject *counts_dict(const Counts *c) {
    PyObject *d = PyDict_New();
    if (d == NULL)
        return NULL;
    for (int i = 0; i < N_COUNTS; i++) {
        PyObject *v = PyLong_FromLongLong(((const int64_t *)c)[i]);
        if (v == NULL || PyDict_SetItemString(d, COUNT_NAMES[i], v) < 0) {
            Py_XDECREF(v);
            Py_DECREF(d);
            return NULL;
        }
        Py_DECREF(v);
    }
    return d;
}

static int set_item(PyObject *d, const char *key, PyObject *v) {
    if (v == NULL)
        return -1;
    int rc = PyDict_SetItemString(d, key, v);
    Py_DECREF(v);
    return rc;
}

/* the link's state (after stop: final), in the keys start() takes */
static PyObject *Cycle_state(Cycle *s, PyObject *Py_UNUSED(ignored)) {
    if (s->running) {
        PyErr_SetString(PyExc_RuntimeError, "native FRI cycle: stop it before reading its state");
        return NULL;
    }
    copy_counts(s);
    PyObject *d = counts_dict(&s->c);
    if (d == NULL)
        return NULL;
    PyObject *pos = Py_None;
    Py_INCREF(pos);
    if (s->have_last_pos) {
        Py_DECREF(pos);
        pos = Py_BuildValue("(ddddddd)", s->last_pos[0], s->last_pos[1], s->last_pos[2], s->last_pos[3],
                            s->last_pos[4], s->last_pos[5], s->last_pos[6]);
    }
    PyObject *seen = PyList_New(s->n_foreign_seen);
    for (int i = 0; seen != NULL && i < s->n_foreign_seen; i++)
        PyList_SET_ITEM(seen, i, Py_BuildValue("(kI)", (unsigned long)s->foreign_ip[i], (unsigned)s->foreign_port[i]));
    if (set_item(d, "last_pos", pos) < 0 || set_item(d, "foreign_seen", seen) < 0 ||
        set_item(d, "have_last_seq", PyLong_FromLong(s->have_last_seq)) < 0 ||
        set_item(d, "last_seq", PyLong_FromLong(s->last_seq)) < 0 ||
        set_item(d, "send_seq", PyLong_FromLong(s->send_seq)) < 0 ||
        set_item(d, "frame", PyLong_FromLongLong(s->frame)) < 0 ||
        set_item(d, "have_min_quality", PyLong_FromLong(s->have_min_quality)) < 0 ||
        set_item(d, "min_quality", PyLong_FromLong(s->min_quality)) < 0) {
        Py_DECREF(d);
        return NULL;
    }
    return d;
}

static PyObject *raise_error(int error, int error_errno) {
    if (error == ERR_OVERFLOW)
        PyErr_SetString(PyExc_OverflowError,
                        "FRI command packet: a joint position is too large for float32 (|x| > 3.4e38); "
                        "the joint target must return radians");
    else {
        errno = error_errno;
        PyErr_SetFromErrno(PyExc_OSError);
    }
    return NULL;
}

/* drain(timeout_s) -> (measurements [(datagram, frame, host_time_s)], notes, counts, running) */
static PyObject *Cycle_drain(Cycle *s, PyObject *args) {
    double timeout_s;
    if (!PyArg_ParseTuple(args, "d", &timeout_s))
        return NULL;
    if (s->slots == NULL) {
        PyErr_SetString(PyExc_RuntimeError, "native FRI cycle: not started");
        return NULL;
    }
    int64_t r = s->r, w;
    int error, running;
    Py_BEGIN_ALLOW_THREADS
    double deadline = monotonic_s() + (timeout_s > 0 ? timeout_s : 0.0);
    struct pollfd pf = {s->data_fd, POLLIN, 0};
    for (;;) {
        STORE(s->consumer_waiting, 1); /* before the checks: a publish after them wakes us */
        if (LOAD(s->w) != r || LOAD(s->nw) != s->nr || LOAD(s->generation) != s->seen_generation || !LOAD(s->running))
            break;
        double left = deadline - monotonic_s();
        if (left <= 0)
            break;
        poll(&pf, 1, (int)(left * 1000.0) + 1);
        clear(s->data_fd);
    }
    STORE(s->consumer_waiting, 0);
    running = LOAD(s->running); /* before w: a thread seen stopped has published all it will */
    w = LOAD(s->w);
    s->seen_generation = LOAD(s->generation);
    error = LOAD(s->error);
    Py_END_ALLOW_THREADS
    if (r == w && error != ERR_NONE) {
        s->error_reported = 1; /* stop() does not raise it again */
        return raise_error(error, s->error_errno);
    }
    Counts published = read_counts(s); /* (after w: at least as new as the slots) */
    PyObject *got = PyList_New((Py_ssize_t)(w - r));
    if (got == NULL)
        return NULL;
    for (int64_t i = r; i < w; i++) {
        Slot *slot = &s->slots[i & (s->capacity - 1)];
        PyObject *item = Py_BuildValue("(y#Ld)", (const char *)slot->data, (Py_ssize_t)MSR_SIZE, (long long)slot->frame,
                                       slot->host_time_s);
        if (item == NULL) {
            Py_DECREF(got);
            return NULL;
        }
        PyList_SET_ITEM(got, (Py_ssize_t)(i - r), item);
    }
    STORE(s->r, w);
    if (LOAD(s->producer_waiting))
        wake(s->space_fd);
    Note notes[N_NOTES];
    int64_t nw = LOAD(s->nw);
    int n_notes = (int)(nw - s->nr);
    for (int i = 0; i < n_notes; i++)
        notes[i] = s->notes[(s->nr + i) % N_NOTES];
    STORE(s->nr, nw);
    PyObject *note_list = PyList_New(n_notes);
    for (int i = 0; note_list != NULL && i < n_notes; i++) {
        Note *n = &notes[i];
        PyObject *data = n->kind == NOTE_BAD ? PyBytes_FromStringAndSize((const char *)n->data, n->value) : Py_None;
        if (n->kind != NOTE_BAD)
            Py_INCREF(data);
        PyList_SET_ITEM(note_list, i, Py_BuildValue("(ikIiN)", n->kind, (unsigned long)n->ip, (unsigned)n->port, n->value, data));
    }
    PyObject *counts = counts_dict(&published);
    if (note_list == NULL || counts == NULL) {
        Py_DECREF(got);
        Py_XDECREF(note_list);
        Py_XDECREF(counts);
        return NULL;
    }
    return Py_BuildValue("(NNNO)", got, note_list, counts, running ? Py_True : Py_False);
}

static PyObject *Cycle_stop(Cycle *s, PyObject *Py_UNUSED(ignored)) {
    join(s);
    release_bufs(s);
    s->running = 0;
    if (s->error != ERR_NONE && !s->error_reported) { /* the thread's error, if no drain() raised it */
        int error = s->error;
        s->error = ERR_NONE;
        return raise_error(error, s->error_errno);
    }
    Py_RETURN_NONE;
}

static PyObject *Cycle_running(Cycle *s, void *Py_UNUSED(closure)) { return PyBool_FromLong(s->running); }

static PyObject *Cycle_ended(Cycle *s, void *Py_UNUSED(closure)) { return PyBool_FromLong(s->ended); }

static PyObject *Cycle_slice_set(Cycle *s, void *Py_UNUSED(closure)) { return PyBool_FromLong(LOAD(s->slice_set)); }

static int Cycle_init(Cycle *s, PyObject *args, PyObject *kwds) {
    static char *kwlist[] = {NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "", kwlist))
        return -1;
    s->stop_fd = eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);
    s->data_fd = eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);
    s->space_fd = eventfd(0, EFD_CLOEXEC | EFD_NONBLOCK);
    if (s->stop_fd < 0 || s->data_fd < 0 || s->space_fd < 0) {
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    return 0;
}

static void Cycle_dealloc(Cycle *s) {
    if (s->thread != 0)
        join(s);
    release_bufs(s);
    PyMem_RawFree(s->slots);
    if (s->stop_fd > 0)
        close(s->stop_fd);
    if (s->data_fd > 0)
        close(s->data_fd);
    if (s->space_fd > 0)
        close(s->space_fd);
    Py_TYPE(s)->tp_free((PyObject *)s);
}

static PyMethodDef Cycle_methods[] = {
    {"start", (PyCFunction)Cycle_start, METH_VARARGS,
     "start(state, answer_ns, loop_ns): run the cycle in a thread of its own from the link's state"},
    {"drain", (PyCFunction)Cycle_drain, METH_VARARGS,
     "drain(timeout_s) -> (measurements, notes, counts, running): wait up to timeout_s for published measurements"},
    {"stop", (PyCFunction)Cycle_stop, METH_NOARGS, "stop the thread (within one wait) and keep its state"},
    {"state", (PyCFunction)Cycle_state, METH_NOARGS, "the link's state after stop(), in start()'s keys"},
    {NULL, NULL, 0, NULL},
};

static PyGetSetDef Cycle_getset[] = {
    {"running", (getter)Cycle_running, NULL, "the thread runs (False after stop() or an error)", NULL},
    {"ended", (getter)Cycle_ended, NULL, "the thread stopped answering at an end condition", NULL},
    {"slice_set", (getter)Cycle_slice_set, NULL, "the thread runs with the short EEVDF slice it asked for", NULL},
    {NULL, NULL, NULL, NULL, NULL},
};

static PyTypeObject CycleType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "study.devices.fri._cycle.Cycle",
    .tp_basicsize = sizeof(Cycle),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_doc = "The FRI remote's cycle in a native thread (see study.devices.fri.native).",
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)Cycle_init,
    .tp_dealloc = (destructor)Cycle_dealloc,
    .tp_methods = Cycle_methods,
    .tp_getset = Cycle_getset,
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_cycle",
                                    "The FRI 1.x remote's cycle in a native thread.", -1, NULL};

PyMODINIT_FUNC PyInit__cycle(void) {
    if (PyType_Ready(&CycleType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&module);
    if (m == NULL)
        return NULL;
    Py_INCREF(&CycleType);
    if (PyModule_AddObject(m, "Cycle", (PyObject *)&CycleType) < 0) {
        Py_DECREF(&CycleType);
        Py_DECREF(m);
        return NULL;
    }
    PyModule_AddIntConstant(m, "NOTE_FOREIGN", NOTE_FOREIGN);
    PyModule_AddIntConstant(m, "NOTE_BAD", NOTE_BAD);
    PyModule_AddIntConstant(m, "NOTE_SEND", NOTE_SEND);
    PyModule_AddIntConstant(m, "INTENT_MONITOR", INTENT_MONITOR);
    PyModule_AddIntConstant(m, "INTENT_GRAVITY", INTENT_GRAVITY);
    return m;
}
