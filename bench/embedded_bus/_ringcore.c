/*
 * The ring data path's hot operations in C (see ring.py for the layout, which
 * this file follows byte for byte, and interface.py for their use).
 *
 * One object, RingView, holds a writable buffer of a ring's mapping (the
 * mmap of ring.Ring) and the ring file's descriptor. Its methods:
 *
 *   publish(slot, records, wake_fds) -> (status, w0, ids)
 *       Under the file's flock: refuse if the slot is bus-off (status 2),
 *       count the records as sent through the broker while faults are set or
 *       earlier such records are not on the bus yet (status 3), else append
 *       them behind the slowest live reader (status 0: ids = readers woken
 *       whose wake socket is not in wake_fds, or whose datagram failed) or
 *       give up when they do not fit (status 1: ids = the laggards). The
 *       sleeping readers are woken after the unlock with one datagram each
 *       on the connected socket wake_fds[client id].
 *   take(slot, r, until, limit, ctx, out) -> (r_new, bad) or None
 *       Records r .. min(write index, until, r + limit): each checked like
 *       ring.bad_record (a bad one counted and skipped), own frames skipped
 *       unless asked for, error frames and FD frames on a classic bus
 *       skipped, the filters applied; a can.Message appended to `out` for
 *       each one left. Stores the slot's read index. None when the slot's
 *       bus-off window overlaps the records (the caller handles that case).
 *   prepare_sleep(slot, r) -> bool
 *       Under the flock: True and the slot's sleeping flag set if nothing
 *       was published beyond r.
 *   wait(slot, r, wake_fd, timeout_s, thread_lock) -> int
 *       prepare_sleep (under thread_lock, ring.Ring's), then, if nothing was
 *       there, wait up to timeout_s for a datagram on the wake socket
 *       without the GIL, take the datagrams and clear the sleeping flag:
 *       2 records were there at the last look, 1 woken, 0 not woken.
 *   release()
 *       Give the buffer back (before the mmap is closed).
 *
 * The caller holds ring.Ring's thread lock around publish and prepare_sleep:
 * flock excludes open files, not threads sharing one.
 */

#define _GNU_SOURCE /* ppoll */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <structmember.h>

#include <errno.h>
#include <poll.h>
#include <stdint.h>
#include <string.h>
#include <time.h>
#include <sys/file.h>
#include <sys/socket.h>

#define HEADER_BYTES 4096
#define SLOT_OFFSET 64
#define SLOT_BYTES 64
#define MAX_SLOTS 60
#define RECORD 80
#define W_OFF 16
#define FLAGS_OFF 24
#define USED_OFF 28
#define CAP_OFF 12
#define S_STATE 0
#define S_CLIENT 4
#define S_FLAGS 6
#define S_SLEEP 8
#define S_READ 16
#define S_SENT 24
#define S_DONE 32
#define S_OFF 40
#define RING_VIA_BROKER 0x1u
#define SLOT_BUS_OFF 0x1u
#define SLOT_LAZY 0x2u

#define ID_EXTENDED 0x80000000u
#define ID_REMOTE 0x40000000u
#define ID_ERROR 0x20000000u
#define ID_MASK 0x1FFFFFFFu
#define FLAG_FD 0x01u
#define FLAG_BRS 0x02u
#define FLAG_ESI 0x04u
#define KNOWN (FLAG_FD | FLAG_BRS | FLAG_ESI)

static const unsigned char FD_OK[65] = {
    1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0,
    0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0,
    0, 0, 1};

/* Offsets of can.Message's slots, found once from its member descriptors. */
enum {
    M_TIMESTAMP, M_ID, M_EXT, M_REMOTE, M_ERROR, M_CHANNEL, M_DLC, M_DATA, M_FD, M_RX, M_BRS,
    M_ESI, M_COUNT
};
static const char *const MEMBER_NAMES[M_COUNT] = {
    "timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame",
    "channel", "dlc", "data", "is_fd", "is_rx", "bitrate_switch", "error_state_indicator"};
static PyTypeObject *message_type = NULL;
static Py_ssize_t member_offset[M_COUNT];

static inline uint64_t ld64(const char *p) { uint64_t v; memcpy(&v, p, 8); return v; }
static inline uint32_t ld32(const char *p) { uint32_t v; memcpy(&v, p, 4); return v; }
static inline uint16_t ld16(const char *p) { uint16_t v; memcpy(&v, p, 2); return v; }
static inline void st64(char *p, uint64_t v) { memcpy(p, &v, 8); }
static inline void st32(char *p, uint32_t v) { memcpy(p, &v, 4); }

typedef struct {
    PyObject_HEAD
    Py_buffer view;
    int have_view;
    int fd;
    uint64_t capacity;
    uint64_t mask;
} RingView;

static int ring_bad(const char *rec) {
    uint32_t cid = ld32(rec + 8);
    unsigned flags = (unsigned char)rec[12];
    unsigned length = (unsigned char)rec[13];
    if (flags & ~KNOWN)
        return 1;
    if (flags & FLAG_FD)
        return length > 64 || !FD_OK[length] || (cid & ID_REMOTE);
    if (flags || length > 8)
        return 1;
    return !(cid & ID_EXTENDED) && (cid & ID_MASK) > 0x7FF;
}

static int view_ok(RingView *self) {
    if (!self->have_view) {
        PyErr_SetString(PyExc_ValueError, "the ring view is released");
        return 0;
    }
    return 1;
}

static int slot_ok(long slot) {
    if (slot < 0 || slot >= MAX_SLOTS) {
        PyErr_Format(PyExc_ValueError, "ring slot %ld out of range", slot);
        return 0;
    }
    return 1;
}

/* flock without holding the GIL when it has to wait. */
static int lock_file(int fd) {
    if (flock(fd, LOCK_EX | LOCK_NB) == 0)
        return 0;
    if (errno != EWOULDBLOCK && errno != EINTR) {
        PyErr_SetFromErrno(PyExc_OSError);
        return -1;
    }
    for (;;) {
        int rc, err;
        Py_BEGIN_ALLOW_THREADS
        rc = flock(fd, LOCK_EX);
        err = errno;
        Py_END_ALLOW_THREADS
        if (rc == 0)
            return 0;
        if (err != EINTR) {
            errno = err;
            PyErr_SetFromErrno(PyExc_OSError);
            return -1;
        }
        if (PyErr_CheckSignals() < 0)
            return -1;
    }
}

static void unlock_file(int fd) { (void)flock(fd, LOCK_UN); }

static int RingView_init(RingView *self, PyObject *args, PyObject *kwds) {
    PyObject *buf;
    int fd;
    static char *kwlist[] = {"buffer", "fd", NULL};
    if (!PyArg_ParseTupleAndKeywords(args, kwds, "Oi", kwlist, &buf, &fd))
        return -1;
    if (self->have_view) {
        PyBuffer_Release(&self->view);
        self->have_view = 0;
    }
    if (PyObject_GetBuffer(buf, &self->view, PyBUF_WRITABLE) < 0)
        return -1;
    self->have_view = 1;
    self->fd = fd;
    const char *base = self->view.buf;
    if (self->view.len < HEADER_BYTES) {
        PyErr_SetString(PyExc_ValueError, "ring buffer shorter than its header");
        goto fail;
    }
    uint32_t cap = ld32(base + CAP_OFF);
    if (cap == 0 || (cap & (cap - 1)) ||
        (uint64_t)self->view.len != HEADER_BYTES + (uint64_t)cap * RECORD) {
        PyErr_SetString(PyExc_ValueError, "ring buffer does not match its header");
        goto fail;
    }
    self->capacity = cap;
    self->mask = cap - 1;
    return 0;
fail:
    PyBuffer_Release(&self->view);
    self->have_view = 0;
    return -1;
}

static void RingView_dealloc(RingView *self) {
    if (self->have_view)
        PyBuffer_Release(&self->view);
    Py_TYPE(self)->tp_free((PyObject *)self);
}

static PyObject *RingView_release(RingView *self, PyObject *Py_UNUSED(ignored)) {
    if (self->have_view) {
        PyBuffer_Release(&self->view);
        self->have_view = 0;
    }
    Py_RETURN_NONE;
}

static void wake_send(PyObject *wake_fds, uint16_t client, PyObject *left) {
    /* One datagram on the reader's connected wake socket; ids without one,
     * or whose send failed other than by a full queue, go back to Python. */
    PyObject *key = PyLong_FromLong(client);
    PyObject *fdo = key && wake_fds != Py_None ? PyDict_GetItemWithError(wake_fds, key) : NULL;
    if (fdo != NULL) {
        long fd = PyLong_AsLong(fdo);
        if (fd >= 0) {
            ssize_t n = send((int)fd, "", 1, MSG_DONTWAIT | MSG_NOSIGNAL);
            if (n == 1 || errno == EAGAIN || errno == EWOULDBLOCK) {
                Py_DECREF(key);
                return;
            }
        }
    }
    PyErr_Clear();
    if (key != NULL) {
        PyList_Append(left, key);
        Py_DECREF(key);
    }
}

static PyObject *RingView_publish(RingView *self, PyObject *args) {
    long me;
    Py_buffer rec;
    PyObject *wake_fds;
    if (!PyArg_ParseTuple(args, "ly*O", &me, &rec, &wake_fds))
        return NULL;
    if (!view_ok(self) || !slot_ok(me) || rec.len % RECORD) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "records must be whole 80-byte records");
        PyBuffer_Release(&rec);
        return NULL;
    }
    char *base = self->view.buf;
    uint64_t n = (uint64_t)rec.len / RECORD;
    if (n > self->capacity) {
        PyBuffer_Release(&rec);
        PyErr_SetString(PyExc_ValueError, "more records than the ring holds");
        return NULL;
    }
    if (lock_file(self->fd) < 0) {
        PyBuffer_Release(&rec);
        return NULL;
    }
    char *myslot = base + SLOT_OFFSET + SLOT_BYTES * me;
    int status = 0;
    uint64_t w = ld64(base + W_OFF);
    uint16_t sleepers[MAX_SLOTS];
    int nsleep = 0;
    uint16_t laggards[MAX_SLOTS];
    int nlag = 0;
    if (ld16(myslot + S_FLAGS) & SLOT_BUS_OFF) {
        status = 2;
    } else if ((ld32(base + FLAGS_OFF) & RING_VIA_BROKER) ||
               ld64(myslot + S_SENT) != ld64(myslot + S_DONE)) {
        st64(myslot + S_SENT, ld64(myslot + S_SENT) + n);
        status = 3;
    } else {
        uint32_t used = ld32(base + USED_OFF);
        if (used > MAX_SLOTS)
            used = MAX_SLOTS;
        uint64_t oldest = w;
        for (uint32_t k = 0; k < used; k++) {
            const char *s = base + SLOT_OFFSET + SLOT_BYTES * k;
            if (ld32(s + S_STATE)) {
                uint64_t read = ld64(s + S_READ);
                if (read < oldest)
                    oldest = read;
            }
        }
        if (w + n - oldest > self->capacity) {
            status = 1;
            uint64_t free = self->capacity - (w - oldest);
            if (free < self->capacity / 2) {
                for (uint32_t k = 0; k < used; k++) {
                    const char *s = base + SLOT_OFFSET + SLOT_BYTES * k;
                    if (ld32(s + S_STATE) && w - ld64(s + S_READ) > self->capacity / 4)
                        laggards[nlag++] = ld16(s + S_CLIENT);
                }
            }
        } else {
            uint64_t start = w & self->mask;
            uint64_t first = n < self->capacity - start ? n : self->capacity - start;
            memcpy(base + HEADER_BYTES + start * RECORD, rec.buf, first * RECORD);
            if (first < n)
                memcpy(base + HEADER_BYTES, (char *)rec.buf + first * RECORD,
                       (n - first) * RECORD);
            __atomic_store_n((uint64_t *)(base + W_OFF), w + n, __ATOMIC_RELEASE);
            uint64_t quarter = self->capacity >> 2;
            for (uint32_t k = 0; k < used; k++) {
                char *s = base + SLOT_OFFSET + SLOT_BYTES * k;
                if (!ld32(s + S_STATE) || !ld32(s + S_SLEEP) || (long)k == me)
                    continue;
                if (!(ld16(s + S_FLAGS) & SLOT_LAZY) || w + n - ld64(s + S_READ) > quarter) {
                    st32(s + S_SLEEP, 0);
                    sleepers[nsleep++] = ld16(s + S_CLIENT);
                }
            }
        }
    }
    unlock_file(self->fd);
    PyBuffer_Release(&rec);
    PyObject *ids = PyList_New(0);
    if (ids == NULL)
        return NULL;
    if (status == 0) {
        for (int i = 0; i < nsleep; i++)
            wake_send(wake_fds, sleepers[i], ids);
    } else if (status == 1) {
        for (int i = 0; i < nlag; i++) {
            PyObject *key = PyLong_FromLong(laggards[i]);
            if (key == NULL || PyList_Append(ids, key) < 0) {
                Py_XDECREF(key);
                Py_DECREF(ids);
                return NULL;
            }
            Py_DECREF(key);
        }
    }
    return Py_BuildValue("(iKN)", status, (unsigned long long)w, ids);
}

static PyObject *RingView_prepare_sleep(RingView *self, PyObject *args) {
    long slot;
    unsigned long long r;
    if (!PyArg_ParseTuple(args, "lK", &slot, &r))
        return NULL;
    if (!view_ok(self) || !slot_ok(slot))
        return NULL;
    char *base = self->view.buf;
    if (lock_file(self->fd) < 0)
        return NULL;
    int empty = ld64(base + W_OFF) <= r;
    if (empty)
        st32(base + SLOT_OFFSET + SLOT_BYTES * slot + S_SLEEP, 1);
    unlock_file(self->fd);
    return PyBool_FromLong(empty);
}

static PyObject *RingView_wait(RingView *self, PyObject *args) {
    long slot;
    unsigned long long r;
    int wake_fd;
    double timeout;
    PyObject *tlock;
    if (!PyArg_ParseTuple(args, "lKidO", &slot, &r, &wake_fd, &timeout, &tlock))
        return NULL;
    if (!view_ok(self) || !slot_ok(slot))
        return NULL;
    char *base = self->view.buf;
    char *sleep_flag = base + SLOT_OFFSET + SLOT_BYTES * slot + S_SLEEP;
    PyObject *got = PyObject_CallMethod(tlock, "acquire", NULL);
    if (got == NULL)
        return NULL;
    Py_DECREF(got);
    int empty = 0;
    int rc = lock_file(self->fd);
    if (rc == 0) {
        empty = ld64(base + W_OFF) <= r;
        if (empty)
            st32(sleep_flag, 1);
        unlock_file(self->fd);
    }
    got = PyObject_CallMethod(tlock, "release", NULL);
    if (got == NULL || rc < 0) {
        Py_XDECREF(got);
        return NULL;
    }
    Py_DECREF(got);
    if (!empty)
        return PyLong_FromLong(2);
    int woken = 0, err = 0;
    if (timeout > 0) {
        if (timeout > 1e6)
            timeout = 1e6;
        struct timespec ts;
        ts.tv_sec = (time_t)timeout;
        ts.tv_nsec = (long)((timeout - (double)ts.tv_sec) * 1e9);
        struct pollfd pfd = {wake_fd, POLLIN, 0};
        int n;
        Py_BEGIN_ALLOW_THREADS
        n = ppoll(&pfd, 1, &ts, NULL);
        err = errno;
        Py_END_ALLOW_THREADS
        if (n > 0) {
            char junk[64];
            while (recv(wake_fd, junk, sizeof junk, MSG_DONTWAIT) > 0)
                woken = 1;
            if (!woken && (pfd.revents & (POLLERR | POLLNVAL)))
                err = EBADF;
            else
                err = 0;
        } else if (n == 0) {
            err = 0;
        } else if (err == EINTR) {
            err = 0;
            if (PyErr_CheckSignals() < 0) {
                st32(sleep_flag, 0);
                return NULL;
            }
        }
    }
    st32(sleep_flag, 0);
    if (err) {
        errno = err;
        return PyErr_SetFromErrno(PyExc_OSError);
    }
    return PyLong_FromLong(woken);
}

static int find_members(PyObject *cls) {
    if (message_type == (PyTypeObject *)cls)
        return 0;
    if (!PyType_Check(cls)) {
        PyErr_SetString(PyExc_TypeError, "the message class must be a type");
        return -1;
    }
    Py_ssize_t offs[M_COUNT];
    for (int i = 0; i < M_COUNT; i++) {
        PyObject *d = PyObject_GetAttrString(cls, MEMBER_NAMES[i]);
        if (d == NULL)
            return -1;
        if (!Py_IS_TYPE(d, &PyMemberDescr_Type) ||
            ((PyMemberDescrObject *)d)->d_member->type != T_OBJECT_EX) {
            Py_DECREF(d);
            PyErr_Format(PyExc_TypeError, "%s.%s is not a slot", ((PyTypeObject *)cls)->tp_name,
                         MEMBER_NAMES[i]);
            return -1;
        }
        offs[i] = ((PyMemberDescrObject *)d)->d_member->offset;
        Py_DECREF(d);
    }
    memcpy(member_offset, offs, sizeof offs);
    Py_INCREF(cls);
    Py_XSETREF(message_type, (PyTypeObject *)cls);
    return 0;
}

static inline void set_member(PyObject *obj, int m, PyObject *value) {
    /* The object is new: its slots are NULL. Steals the reference. */
    *(PyObject **)((char *)obj + member_offset[m]) = value;
}

static inline PyObject *new_bool(int v) { return Py_NewRef(v ? Py_True : Py_False); }

static PyObject *make_message(const char *rec, PyObject *channel, uint16_t me) {
    double ts;
    memcpy(&ts, rec, 8);
    uint32_t cid = ld32(rec + 8);
    unsigned flags = (unsigned char)rec[12];
    unsigned length = (unsigned char)rec[13];
    uint16_t src = ld16(rec + 14);
    int remote = (cid & ID_REMOTE) != 0;
    PyObject *tsv = PyFloat_FromDouble(ts);
    PyObject *idv = PyLong_FromUnsignedLong(cid & ID_MASK);
    PyObject *dlcv = PyLong_FromLong(length);
    PyObject *data = PyByteArray_FromStringAndSize(remote ? "" : rec + 16, remote ? 0 : length);
    PyObject *msg = tsv && idv && dlcv && data ? message_type->tp_alloc(message_type, 0) : NULL;
    if (msg == NULL) {
        Py_XDECREF(tsv);
        Py_XDECREF(idv);
        Py_XDECREF(dlcv);
        Py_XDECREF(data);
        return NULL;
    }
    set_member(msg, M_TIMESTAMP, tsv);
    set_member(msg, M_ID, idv);
    set_member(msg, M_EXT, new_bool(cid & ID_EXTENDED));
    set_member(msg, M_REMOTE, new_bool(remote));
    set_member(msg, M_ERROR, new_bool(cid & ID_ERROR));
    set_member(msg, M_CHANNEL, Py_NewRef(channel));
    set_member(msg, M_DLC, dlcv);
    set_member(msg, M_DATA, data);
    set_member(msg, M_FD, new_bool(flags & FLAG_FD));
    set_member(msg, M_RX, new_bool(src != me));
    set_member(msg, M_BRS, new_bool(flags & FLAG_BRS));
    set_member(msg, M_ESI, new_bool(flags & FLAG_ESI));
    return msg;
}

typedef struct {
    uint32_t id, mask;
    int extended; /* -1: either */
} Filter;

/* ctx = (client id, receive_own, fd bus, receive_error_frames, filters or None,
 *        channel, message class); filters = ((can_id, can_mask, extended or None), ...) */
static PyObject *RingView_take(RingView *self, PyObject *args) {
    long slot;
    unsigned long long r, until, limit;
    PyObject *ctx, *out;
    if (!PyArg_ParseTuple(args, "lKKKO!O!", &slot, &r, &until, &limit, &PyTuple_Type, &ctx,
                          &PyList_Type, &out))
        return NULL;
    if (!view_ok(self) || !slot_ok(slot))
        return NULL;
    long me;
    int own, fdbus, errframes;
    PyObject *filters, *channel, *cls;
    if (!PyArg_ParseTuple(ctx, "lpppOOO", &me, &own, &fdbus, &errframes, &filters, &channel,
                          &cls))
        return NULL;
    if (find_members(cls) < 0)
        return NULL;
    Filter flt[16];
    Filter *fl = flt;
    Py_ssize_t nf = -1;
    PyObject *result = NULL;
    if (filters != Py_None) {
        if (!PyTuple_Check(filters)) {
            PyErr_SetString(PyExc_TypeError, "filters must be a tuple");
            return NULL;
        }
        nf = PyTuple_GET_SIZE(filters);
        if (nf > 16 && (fl = PyMem_Malloc(sizeof(Filter) * nf)) == NULL)
            return PyErr_NoMemory();
        for (Py_ssize_t i = 0; i < nf; i++) {
            PyObject *ext;
            unsigned long id, mask;
            if (!PyArg_ParseTuple(PyTuple_GET_ITEM(filters, i), "kkO", &id, &mask, &ext))
                goto done;
            fl[i].id = (uint32_t)id;
            fl[i].mask = (uint32_t)mask;
            fl[i].extended = ext == Py_None ? -1 : PyObject_IsTrue(ext);
        }
    }
    char *base = self->view.buf;
    char *s = base + SLOT_OFFSET + SLOT_BYTES * slot;
    uint64_t w = __atomic_load_n((uint64_t *)(base + W_OFF), __ATOMIC_ACQUIRE);
    if (w > until)
        w = until;
    if (w <= r) {
        result = Py_BuildValue("(Ki)", r, 0);
        goto done;
    }
    uint64_t off_from = ld64(s + S_OFF), off_until = ld64(s + S_OFF + 8);
    if (off_from < w && off_until > r) {
        result = Py_NewRef(Py_None);
        goto done;
    }
    if (w - r > limit)
        w = r + limit;
    if (w - r > self->capacity)
        r = w - self->capacity; /* cannot happen with a live slot; stay in bounds */
    long bad = 0;
    char rec[RECORD];
    Py_ssize_t out0 = PyList_GET_SIZE(out);
    for (uint64_t i = r; i < w; i++) {
        /* A copy first: a writer that wrongly overwrote the record cannot
         * change it between the checks and the message. */
        memcpy(rec, base + HEADER_BYTES + (i & self->mask) * RECORD, RECORD);
        if (ring_bad(rec)) {
            bad++;
            continue;
        }
        uint32_t cid = ld32(rec + 8);
        unsigned flags = (unsigned char)rec[12];
        if (ld16(rec + 14) == (uint16_t)me && !own)
            continue;
        if (cid & ID_ERROR) {
            if (!errframes)
                continue;
        } else if ((flags & FLAG_FD) && !fdbus) {
            continue;
        }
        if (nf >= 0) {
            int ext = (cid & ID_EXTENDED) != 0, hit = 0;
            uint32_t id = cid & ID_MASK;
            for (Py_ssize_t k = 0; k < nf && !hit; k++)
                hit = (fl[k].extended < 0 || fl[k].extended == ext) &&
                      ((fl[k].id ^ id) & fl[k].mask) == 0;
            if (!hit)
                continue;
        }
        PyObject *msg = make_message(rec, channel, (uint16_t)me);
        if (msg == NULL || PyList_Append(out, msg) < 0) {
            /* Out of memory: none of this call's records taken, so that a
             * retry takes them again, each once. */
            Py_XDECREF(msg);
            PyObject *err_type, *err_value, *err_tb;
            PyErr_Fetch(&err_type, &err_value, &err_tb);
            (void)PyList_SetSlice(out, out0, PyList_GET_SIZE(out), NULL);
            PyErr_Restore(err_type, err_value, err_tb);
            goto done;
        }
        Py_DECREF(msg);
    }
    st64(s + S_READ, w);
    result = Py_BuildValue("(Kl)", (unsigned long long)w, bad);
done:
    if (fl != flt)
        PyMem_Free(fl);
    return result;
}

static PyObject *ring_bad_record(PyObject *Py_UNUSED(mod), PyObject *args) {
    Py_buffer b;
    Py_ssize_t off;
    if (!PyArg_ParseTuple(args, "y*n", &b, &off))
        return NULL;
    if (off < 0 || off + RECORD > b.len) {
        PyBuffer_Release(&b);
        PyErr_SetString(PyExc_ValueError, "no whole record at that offset");
        return NULL;
    }
    int bad = ring_bad((const char *)b.buf + off);
    PyBuffer_Release(&b);
    return PyBool_FromLong(bad);
}

static PyMethodDef RingView_methods[] = {
    {"publish", (PyCFunction)RingView_publish, METH_VARARGS,
     "publish(slot, records, wake_fds) -> (status, w0, ids): append under the ring's lock."},
    {"take", (PyCFunction)RingView_take, METH_VARARGS,
     "take(slot, r, until, limit, ctx, out) -> (r_new, bad) or None: read new records."},
    {"prepare_sleep", (PyCFunction)RingView_prepare_sleep, METH_VARARGS,
     "prepare_sleep(slot, r) -> bool: set the sleeping flag if nothing is beyond r."},
    {"wait", (PyCFunction)RingView_wait, METH_VARARGS,
     "wait(slot, r, wake_fd, timeout_s, thread_lock) -> 2 data there, 1 woken, 0 not."},
    {"release", (PyCFunction)RingView_release, METH_NOARGS, "Give the mapping's buffer back."},
    {NULL, NULL, 0, NULL}};

static PyTypeObject RingViewType = {
    PyVarObject_HEAD_INIT(NULL, 0).tp_name = "bench.embedded_bus._ringcore.RingView",
    .tp_doc = "RingView(buffer, fd): the ring's hot operations on a writable mapping.",
    .tp_basicsize = sizeof(RingView),
    .tp_flags = Py_TPFLAGS_DEFAULT,
    .tp_new = PyType_GenericNew,
    .tp_init = (initproc)RingView_init,
    .tp_dealloc = (destructor)RingView_dealloc,
    .tp_methods = RingView_methods,
};

static PyMethodDef module_methods[] = {
    {"bad_record", ring_bad_record, METH_VARARGS,
     "bad_record(buffer, offset) -> bool: the record cannot be a frame of the bus."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef moduledef = {
    PyModuleDef_HEAD_INIT, "_ringcore", "The ring data path's hot operations in C.", -1,
    module_methods};

PyMODINIT_FUNC PyInit__ringcore(void) {
    if (PyType_Ready(&RingViewType) < 0)
        return NULL;
    PyObject *m = PyModule_Create(&moduledef);
    if (m == NULL)
        return NULL;
    if (PyModule_AddObjectRef(m, "RingView", (PyObject *)&RingViewType) < 0 ||
        PyModule_AddIntConstant(m, "RECORD_SIZE", RECORD) < 0) {
        Py_DECREF(m);
        return NULL;
    }
    return m;
}
