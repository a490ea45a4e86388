/* fusiond_client.h -- receive fusiond poses in a C program (a haptic loop). C99, POSIX sockets, no other
 * dependency, a single header: every function is static.
 *
 *   #define _POSIX_C_SOURCE 200809L     (before any #include: getaddrinfo, clock_gettime)
 *   #include "fusiond_client.h"
 *
 *   fdc_client c;
 *   if (fdc_open(&c, "127.0.0.1", 47810, FDC_ALL_STYLUSES) != FDC_OK) ...;
 *   for (;;) {                                   // the caller's loop, e.g. 1 kHz
 *       fdc_pose pose;
 *       while (fdc_poll(&c, fdc_now_us(), &pose) == 1)   // never blocks
 *           use(pose.p, pose.q, fdc_now_us() - pose.ts); // the pose's age, us
 *       ...
 *   }
 *   fdc_close(&c);
 *
 * fdc_poll sends `sub` once a second (the lease is 5 s), echoes the daemon's return-address cookie
 * (docs/PROTOCOL.md, "Return-address check"), and so re-subscribes by itself after a daemon restart.
 * fdc_decode_pose is the decoder alone: a minimal MessagePack map reader for exactly the pose keys
 * (unknown keys skipped, whatever their value); it never reads outside the buffer and returns an error
 * code (< 0) for anything else.  Units: p mm, q [w, x, y, z], ypr degrees, ts/lat us.
 */
#ifndef FUSIOND_CLIENT_H
#define FUSIOND_CLIENT_H

#include <stddef.h>
#include <stdint.h>
#include <string.h>
#include <math.h>

#ifndef FDC_NO_SOCKETS
#include <errno.h>
#include <fcntl.h>
#include <netdb.h>
#include <stdio.h>
#include <sys/socket.h>
#include <sys/types.h>
#include <time.h>
#include <unistd.h>
#endif

/* ---- results ---------------------------------------------------------------------------------------- */
enum {
    FDC_OK = 0,
    FDC_ERR_TRUNCATED = -1,   /* the datagram ends inside a value */
    FDC_ERR_NOT_MAP = -2,     /* the top-level value is not a map */
    FDC_ERR_BAD_TYPE = -3,    /* a known key has a value of the wrong type (or a non-string key) */
    FDC_ERR_MISSING_KEY = -4, /* a required pose key is absent */
    FDC_ERR_VERSION = -5,     /* v is not 1 */
    FDC_ERR_NOT_POSE = -6,    /* t is not "pose" (an ack is reported by fdc_decode_ack) */
    FDC_ERR_TOO_DEEP = -7,    /* unknown values nested deeper than FDC_MAX_DEPTH */
    FDC_ERR_TRAILING = -8,    /* bytes after the map */
    FDC_ERR_NON_FINITE = -9,  /* NaN or infinity in a number */
    FDC_ERR_RANGE = -10,      /* an integer outside its range */
    FDC_ERR_SOCKET = -20,     /* fdc_open: socket / resolve failed (errno tells) */
};

#define FDC_ALL_STYLUSES (-1)
#define FDC_MAX_DEPTH 8
#define FDC_MAX_COOKIE 64
#define FDC_SUB_PAD_TO 64
#define FDC_RENEW_US 1000000u

typedef struct {
    int dev;              /* stylus id, 0-255 */
    uint32_t seq;         /* the daemon's pose counter */
    uint64_t ts;          /* IMU sample instant, daemon clock (UNIX epoch), us */
    uint32_t imu_seq;
    double p[3];          /* tip, mm */
    double q[4];          /* w, x, y, z */
    double ypr[3];        /* degrees */
    int m;                /* flags: 1 stereo fix, 2 DMP fix since the previous pose */
    int64_t lat;          /* arrival -> send in the daemon, us */
    double ps, qs;        /* 1-sigma: position mm, orientation deg; NAN when absent */
    uint32_t ov;          /* IMU samples merged under overload; 0 when absent */
} fdc_pose;

/* ---- MessagePack reading ---------------------------------------------------------------------------- */
typedef struct {
    const uint8_t *p, *end;
} fdc_rd;

static inline int fdc__need(fdc_rd *r, size_t n) { return (size_t)(r->end - r->p) >= n ? FDC_OK : FDC_ERR_TRUNCATED; }

static inline uint64_t fdc__be(const uint8_t *b, int n) {
    uint64_t v = 0;
    for (int i = 0; i < n; i++) v = (v << 8) | b[i];
    return v;
}

/* Length of a str/bin/array/map header at r (tag consumed); kind: 's' str, 'b' bin, 'a' array, 'm' map. */
static inline int fdc__container(fdc_rd *r, uint8_t tag, char *kind, uint32_t *len) {
    int nb = 0;
    if (tag >= 0xa0 && tag <= 0xbf) { *kind = 's'; *len = tag & 0x1f; return FDC_OK; }
    if (tag >= 0x90 && tag <= 0x9f) { *kind = 'a'; *len = tag & 0x0f; return FDC_OK; }
    if (tag >= 0x80 && tag <= 0x8f) { *kind = 'm'; *len = tag & 0x0f; return FDC_OK; }
    switch (tag) {
    case 0xd9: *kind = 's'; nb = 1; break;
    case 0xda: *kind = 's'; nb = 2; break;
    case 0xdb: *kind = 's'; nb = 4; break;
    case 0xc4: *kind = 'b'; nb = 1; break;
    case 0xc5: *kind = 'b'; nb = 2; break;
    case 0xc6: *kind = 'b'; nb = 4; break;
    case 0xdc: *kind = 'a'; nb = 2; break;
    case 0xdd: *kind = 'a'; nb = 4; break;
    case 0xde: *kind = 'm'; nb = 2; break;
    case 0xdf: *kind = 'm'; nb = 4; break;
    default: return FDC_ERR_BAD_TYPE;
    }
    if (fdc__need(r, (size_t)nb)) return FDC_ERR_TRUNCATED;
    *len = (uint32_t)fdc__be(r->p, nb);
    r->p += nb;
    return FDC_OK;
}

/* Skip one value of any type (depth-limited). */
static inline int fdc__skip(fdc_rd *r, int depth) {
    if (depth > FDC_MAX_DEPTH) return FDC_ERR_TOO_DEEP;
    if (fdc__need(r, 1)) return FDC_ERR_TRUNCATED;
    uint8_t tag = *r->p++;
    size_t n = 0;
    if (tag <= 0x7f || tag >= 0xe0 || tag == 0xc0 || tag == 0xc2 || tag == 0xc3) return FDC_OK;
    switch (tag) {
    case 0xcc: case 0xd0: n = 1; break;
    case 0xcd: case 0xd1: n = 2; break;
    case 0xce: case 0xd2: case 0xca: n = 4; break;
    case 0xcf: case 0xd3: case 0xcb: n = 8; break;
    case 0xd4: n = 2; break; case 0xd5: n = 3; break; case 0xd6: n = 5; break;  /* fixext: type + data */
    case 0xd7: n = 9; break; case 0xd8: n = 17; break;
    case 0xc7: case 0xc8: case 0xc9: {                                          /* ext 8/16/32 */
        int nb = tag == 0xc7 ? 1 : tag == 0xc8 ? 2 : 4;
        if (fdc__need(r, (size_t)nb)) return FDC_ERR_TRUNCATED;
        n = (size_t)fdc__be(r->p, nb) + 1;
        r->p += nb;
        break;
    }
    case 0xc1: return FDC_ERR_BAD_TYPE;  /* never used */
    default: {
        char kind;
        uint32_t len;
        int e = fdc__container(r, tag, &kind, &len);
        if (e) return e;
        if (kind == 's' || kind == 'b') { n = len; break; }
        uint64_t items = kind == 'm' ? 2ull * len : len;
        if (items > (uint64_t)(r->end - r->p)) return FDC_ERR_TRUNCATED;  /* each item is >= 1 byte */
        for (uint64_t i = 0; i < items; i++) {
            e = fdc__skip(r, depth + 1);
            if (e) return e;
        }
        return FDC_OK;
    }
    }
    if (fdc__need(r, n)) return FDC_ERR_TRUNCATED;
    r->p += n;
    return FDC_OK;
}

/* An integer (any MessagePack int encoding) into *v (int64; uint64 above INT64_MAX: FDC_ERR_RANGE unless
 * allow_u64, then stored in *u). */
static inline int fdc__int(fdc_rd *r, int64_t *v, uint64_t *u) {
    if (fdc__need(r, 1)) return FDC_ERR_TRUNCATED;
    uint8_t tag = *r->p;
    if (tag <= 0x7f) { r->p++; *v = tag; if (u) *u = tag; return FDC_OK; }
    if (tag >= 0xe0) { r->p++; *v = (int8_t)tag; if (u) *u = 0; return *v < 0 && u ? FDC_ERR_RANGE : FDC_OK; }
    int n, sign;
    switch (tag) {
    case 0xcc: n = 1; sign = 0; break; case 0xcd: n = 2; sign = 0; break;
    case 0xce: n = 4; sign = 0; break; case 0xcf: n = 8; sign = 0; break;
    case 0xd0: n = 1; sign = 1; break; case 0xd1: n = 2; sign = 1; break;
    case 0xd2: n = 4; sign = 1; break; case 0xd3: n = 8; sign = 1; break;
    default: return FDC_ERR_BAD_TYPE;
    }
    if (fdc__need(r, (size_t)n + 1)) return FDC_ERR_TRUNCATED;
    uint64_t raw = fdc__be(r->p + 1, n);
    r->p += n + 1;
    if (sign) {
        int64_t s;
        if (n == 1) s = (int8_t)raw; else if (n == 2) s = (int16_t)raw; else if (n == 4) s = (int32_t)raw;
        else s = (int64_t)raw;
        *v = s;
        if (u) { if (s < 0) return FDC_ERR_RANGE; *u = (uint64_t)s; }
        return FDC_OK;
    }
    if (u) *u = raw;
    if (raw > (uint64_t)INT64_MAX) { *v = INT64_MAX; return u ? FDC_OK : FDC_ERR_RANGE; }
    *v = (int64_t)raw;
    return FDC_OK;
}

/* A number: int or float32/float64, finite. */
static inline int fdc__num(fdc_rd *r, double *x) {
    if (fdc__need(r, 1)) return FDC_ERR_TRUNCATED;
    uint8_t tag = *r->p;
    if (tag == 0xcb) {
        if (fdc__need(r, 9)) return FDC_ERR_TRUNCATED;
        uint64_t b = fdc__be(r->p + 1, 8);
        double d;
        memcpy(&d, &b, 8);
        r->p += 9;
        *x = d;
    } else if (tag == 0xca) {
        if (fdc__need(r, 5)) return FDC_ERR_TRUNCATED;
        uint32_t b = (uint32_t)fdc__be(r->p + 1, 4);
        float f;
        memcpy(&f, &b, 4);
        r->p += 5;
        *x = f;
    } else {
        int64_t v;
        int e = fdc__int(r, &v, NULL);
        if (e == FDC_ERR_RANGE) { *x = 18446744073709551615.0; return FDC_OK; }
        if (e) return e;
        *x = (double)v;
        return FDC_OK;
    }
    return isfinite(*x) ? FDC_OK : FDC_ERR_NON_FINITE;
}

static inline int fdc__vec(fdc_rd *r, double *out, uint32_t n) {
    if (fdc__need(r, 1)) return FDC_ERR_TRUNCATED;
    uint8_t tag = *r->p++;
    char kind;
    uint32_t len;
    int e = fdc__container(r, tag, &kind, &len);
    if (e) return e == FDC_ERR_TRUNCATED ? e : FDC_ERR_BAD_TYPE;
    if (kind != 'a' || len != n) return FDC_ERR_BAD_TYPE;
    for (uint32_t i = 0; i < n; i++) {
        e = fdc__num(r, &out[i]);
        if (e) return e;
    }
    return FDC_OK;
}

/* A key (str) as pointer + length. */
static inline int fdc__key(fdc_rd *r, const uint8_t **k, uint32_t *klen) {
    if (fdc__need(r, 1)) return FDC_ERR_TRUNCATED;
    uint8_t tag = *r->p++;
    char kind;
    int e = fdc__container(r, tag, &kind, klen);
    if (e == FDC_ERR_TRUNCATED) return e;
    if (e || kind != 's') return FDC_ERR_BAD_TYPE;
    if (fdc__need(r, *klen)) return FDC_ERR_TRUNCATED;
    *k = r->p;
    r->p += *klen;
    return FDC_OK;
}

#define FDC__IS(k, klen, lit) ((klen) == sizeof(lit) - 1 && memcmp((k), (lit), sizeof(lit) - 1) == 0)

/* Read the map header; *n pairs. */
static inline int fdc__map(fdc_rd *r, uint32_t *n) {
    if (fdc__need(r, 1)) return FDC_ERR_TRUNCATED;
    uint8_t tag = *r->p++;
    char kind;
    int e = fdc__container(r, tag, &kind, n);
    if (e == FDC_ERR_TRUNCATED) return e;
    if (e || kind != 'm') return FDC_ERR_NOT_MAP;
    return FDC_OK;
}

/* t's value: 1 "pose", 2 "ack", 0 other string */
static inline int fdc__type(fdc_rd *r, int *t) {
    const uint8_t *s;
    uint32_t n;
    int e = fdc__key(r, &s, &n);
    if (e) return e;
    *t = FDC__IS(s, n, "pose") ? 1 : FDC__IS(s, n, "ack") ? 2 : 0;
    return FDC_OK;
}

/* Decode a `pose` datagram into *out: FDC_OK or an FDC_ERR_* code (never reads outside [data, data+len)). */
static inline int fdc_decode_pose(const void *data, size_t len, fdc_pose *out) {
    fdc_rd r = {(const uint8_t *)data, (const uint8_t *)data + len};
    uint32_t n;
    int e = fdc__map(&r, &n);
    if (e) return e;
    enum { K_V = 1, K_T = 2, K_DEV = 4, K_SEQ = 8, K_TS = 16, K_IMUSEQ = 32, K_P = 64, K_Q = 128, K_YPR = 256,
           K_M = 512, K_LAT = 1024 };
    const unsigned required = 2047;
    unsigned seen = 0;
    int t = 1;
    int64_t v = 1;
    out->ps = NAN;
    out->qs = NAN;
    out->ov = 0;
    for (uint32_t i = 0; i < n; i++) {
        const uint8_t *k;
        uint32_t kl;
        int64_t iv;
        uint64_t uv;
        e = fdc__key(&r, &k, &kl);
        if (e) return e;
        if (FDC__IS(k, kl, "v")) { if ((e = fdc__int(&r, &v, NULL))) return e == FDC_ERR_RANGE ? FDC_ERR_VERSION : e; seen |= K_V; }
        else if (FDC__IS(k, kl, "t")) { if ((e = fdc__type(&r, &t))) return e; seen |= K_T; }
        else if (FDC__IS(k, kl, "dev")) {
            if ((e = fdc__int(&r, &iv, NULL))) return e;
            if (iv < 0 || iv > 255) return FDC_ERR_RANGE;
            out->dev = (int)iv; seen |= K_DEV;
        } else if (FDC__IS(k, kl, "seq") || FDC__IS(k, kl, "imu_seq")) {
            if ((e = fdc__int(&r, &iv, NULL))) return e;
            if (iv < 0 || iv > 0xFFFFFFFFll) return FDC_ERR_RANGE;
            if (kl == 3) { out->seq = (uint32_t)iv; seen |= K_SEQ; } else { out->imu_seq = (uint32_t)iv; seen |= K_IMUSEQ; }
        } else if (FDC__IS(k, kl, "ts")) { if ((e = fdc__int(&r, &iv, &uv))) return e; out->ts = uv; seen |= K_TS; }
        else if (FDC__IS(k, kl, "p")) { if ((e = fdc__vec(&r, out->p, 3))) return e; seen |= K_P; }
        else if (FDC__IS(k, kl, "q")) { if ((e = fdc__vec(&r, out->q, 4))) return e; seen |= K_Q; }
        else if (FDC__IS(k, kl, "ypr")) { if ((e = fdc__vec(&r, out->ypr, 3))) return e; seen |= K_YPR; }
        else if (FDC__IS(k, kl, "m")) {
            if ((e = fdc__int(&r, &iv, NULL))) return e;
            if (iv < 0 || iv > 3) return FDC_ERR_RANGE;
            out->m = (int)iv; seen |= K_M;
        } else if (FDC__IS(k, kl, "lat")) { if ((e = fdc__int(&r, &iv, NULL))) return e; out->lat = iv; seen |= K_LAT; }
        else if (FDC__IS(k, kl, "ps") || FDC__IS(k, kl, "qs")) {
            double x;
            if (r.p < r.end && *r.p == 0xc0) { r.p++; continue; }  /* nil: absent */
            if ((e = fdc__num(&r, &x))) return e;
            if (x < 0) return FDC_ERR_RANGE;
            if (k[0] == 'p') out->ps = x; else out->qs = x;
        } else if (FDC__IS(k, kl, "ov")) {
            if (r.p < r.end && *r.p == 0xc0) { r.p++; continue; }
            if ((e = fdc__int(&r, &iv, NULL))) return e;
            if (iv < 1 || iv > 65535) return FDC_ERR_RANGE;
            out->ov = (uint32_t)iv;
        } else if ((e = fdc__skip(&r, 1))) return e;
    }
    if (r.p != r.end) return FDC_ERR_TRAILING;
    if (!(seen & K_V) || !(seen & K_T)) return FDC_ERR_MISSING_KEY;
    if (v != 1) return FDC_ERR_VERSION;
    if (t != 1) return FDC_ERR_NOT_POSE;
    if ((seen & required) != required) return FDC_ERR_MISSING_KEY;
    return FDC_OK;
}

/* Decode an `ack`: *lease_s, and its cookie (copied to ck, *ck_len; 0 when absent). FDC_OK or an error. */
static inline int fdc_decode_ack(const void *data, size_t len, int *lease_s, uint8_t ck[FDC_MAX_COOKIE], size_t *ck_len) {
    fdc_rd r = {(const uint8_t *)data, (const uint8_t *)data + len};
    uint32_t n;
    int e = fdc__map(&r, &n);
    if (e) return e;
    int t = 0, have_lease = 0;
    int64_t v = 0;
    *ck_len = 0;
    for (uint32_t i = 0; i < n; i++) {
        const uint8_t *k;
        uint32_t kl;
        int64_t iv;
        if ((e = fdc__key(&r, &k, &kl))) return e;
        if (FDC__IS(k, kl, "v")) { if ((e = fdc__int(&r, &v, NULL))) return e; }
        else if (FDC__IS(k, kl, "t")) { if ((e = fdc__type(&r, &t))) return e; }
        else if (FDC__IS(k, kl, "lease_s")) {
            if ((e = fdc__int(&r, &iv, NULL))) return e;
            if (iv < 0 || iv > 3600) return FDC_ERR_RANGE;
            *lease_s = (int)iv; have_lease = 1;
        } else if (FDC__IS(k, kl, "ck") && r.p < r.end && *r.p != 0xc0) {
            char kind;
            uint32_t cl;
            uint8_t tag = *r.p++;
            if ((e = fdc__container(&r, tag, &kind, &cl))) return e;
            if (kind != 'b') return FDC_ERR_BAD_TYPE;
            if (cl > FDC_MAX_COOKIE) return FDC_ERR_RANGE;
            if (fdc__need(&r, cl)) return FDC_ERR_TRUNCATED;
            memcpy(ck, r.p, cl);
            *ck_len = cl;
            r.p += cl;
        } else if ((e = fdc__skip(&r, 1))) return e;
    }
    if (r.p != r.end) return FDC_ERR_TRAILING;
    if (v != 1) return FDC_ERR_VERSION;
    if (t != 2) return FDC_ERR_NOT_POSE;
    return have_lease ? FDC_OK : FDC_ERR_MISSING_KEY;
}

/* ---- MessagePack writing: the sub datagram ---------------------------------------------------------- */
static inline size_t fdc__put_str(uint8_t *b, const char *s) {
    size_t n = strlen(s);
    b[0] = (uint8_t)(0xa0 | n);
    memcpy(b + 1, s, n);
    return n + 1;
}

/* A `sub` for stylus dev (FDC_ALL_STYLUSES: nil) with seq and cookie ck (ck_len 0: empty), padded with
 * `pad` to at least FDC_SUB_PAD_TO bytes; returns its length (buf holds >= 160 bytes). */
static inline size_t fdc_encode_sub(uint8_t *buf, int dev, uint32_t seq, const uint8_t *ck, size_t ck_len) {
    size_t o = 0;
    buf[o++] = 0x86;  /* map of 6 */
    o += fdc__put_str(buf + o, "v"); buf[o++] = 0x01;
    o += fdc__put_str(buf + o, "t"); o += fdc__put_str(buf + o, "sub");
    o += fdc__put_str(buf + o, "dev");
    if (dev < 0) buf[o++] = 0xc0; else { buf[o++] = 0xcc; buf[o++] = (uint8_t)dev; }
    o += fdc__put_str(buf + o, "seq");
    buf[o++] = 0xce;
    for (int i = 3; i >= 0; i--) buf[o++] = (uint8_t)(seq >> (8 * i));
    if (ck_len > FDC_MAX_COOKIE) ck_len = 0;
    o += fdc__put_str(buf + o, "ck"); buf[o++] = 0xc4; buf[o++] = (uint8_t)ck_len;
    if (ck_len) memcpy(buf + o, ck, ck_len);
    o += ck_len;
    o += fdc__put_str(buf + o, "pad"); buf[o++] = 0xc4;
    size_t pad = o + 1 < FDC_SUB_PAD_TO ? FDC_SUB_PAD_TO - (o + 1) : 0;
    buf[o++] = (uint8_t)pad;
    memset(buf + o, 0, pad);
    return o + pad;
}

#ifndef FDC_NO_SOCKETS
/* ---- the client ------------------------------------------------------------------------------------- */
typedef struct {
    int fd;
    struct sockaddr_storage daemon;
    socklen_t daemon_len;
    int dev;
    uint32_t seq;
    uint64_t next_sub_us;
    uint8_t ck[FDC_MAX_COOKIE];
    size_t ck_len;
    int leased;                   /* the latest ack granted a lease */
    uint64_t poses, acks, errors; /* received poses, acks; undecodable datagrams */
    int last_error;               /* the latest decode error (FDC_ERR_*) */
} fdc_client;

/* Wall clock (UNIX epoch), us: the daemon's clock on the same host (or NTP-synced). */
static inline uint64_t fdc_now_us(void) {
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (uint64_t)ts.tv_sec * 1000000u + (uint64_t)ts.tv_nsec / 1000u;
}

/* Open a non-blocking UDP socket towards the daemon's publish socket host:port. */
static inline int fdc_open(fdc_client *c, const char *host, int port, int dev) {
    memset(c, 0, sizeof *c);
    c->fd = -1;
    c->dev = dev;
    char ps[16];
    snprintf(ps, sizeof ps, "%d", port);
    struct addrinfo hints, *res = NULL;
    memset(&hints, 0, sizeof hints);
    hints.ai_socktype = SOCK_DGRAM;
    if (getaddrinfo(host, ps, &hints, &res) != 0 || !res) return FDC_ERR_SOCKET;
    memcpy(&c->daemon, res->ai_addr, res->ai_addrlen);
    c->daemon_len = (socklen_t)res->ai_addrlen;
    c->fd = socket(res->ai_family, SOCK_DGRAM, 0);
    freeaddrinfo(res);
    if (c->fd < 0) return FDC_ERR_SOCKET;
    int rcv = 1 << 20;
    setsockopt(c->fd, SOL_SOCKET, SO_RCVBUF, &rcv, sizeof rcv);
    int fl = fcntl(c->fd, F_GETFL, 0);
    if (fl < 0 || fcntl(c->fd, F_SETFL, fl | O_NONBLOCK) < 0) { close(c->fd); c->fd = -1; return FDC_ERR_SOCKET; }
    return FDC_OK;
}

static inline void fdc__sub(fdc_client *c, uint64_t now_us) {
    uint8_t buf[160];
    c->seq++;
    size_t n = fdc_encode_sub(buf, c->dev, c->seq, c->ck, c->ck_len);
    (void)sendto(c->fd, buf, n, 0, (const struct sockaddr *)&c->daemon, c->daemon_len);  /* lost: next time */
    c->next_sub_us = now_us + FDC_RENEW_US;
}

/* Renew when due, then take at most one waiting datagram: 1 with *out filled (a pose), 0 when nothing (more)
 * waits for now.  Never blocks.  Call it in a loop until it returns 0. */
static inline int fdc_poll(fdc_client *c, uint64_t now_us, fdc_pose *out) {
    if (now_us >= c->next_sub_us) fdc__sub(c, now_us);
    uint8_t buf[2048];
    for (;;) {
        ssize_t n = recv(c->fd, buf, sizeof buf, 0);
        if (n < 0) return 0;  /* EAGAIN (nothing waits), or an ICMP error of a sub (daemon down) */
        int e = fdc_decode_pose(buf, (size_t)n, out);
        if (e == FDC_OK) { c->poses++; return 1; }
        if (e == FDC_ERR_NOT_POSE) {
            int lease = 0;
            uint8_t ck[FDC_MAX_COOKIE];
            size_t ckl = 0;
            if (fdc_decode_ack(buf, (size_t)n, &lease, ck, &ckl) == FDC_OK) {
                c->acks++;
                int fresh = ckl && (ckl != c->ck_len || memcmp(ck, c->ck, ckl) != 0);
                if (ckl) { memcpy(c->ck, ck, ckl); c->ck_len = ckl; }
                c->leased = lease > 0;
                if (!c->leased && fresh) fdc__sub(c, now_us);  /* a challenge: echo the cookie at once */
                continue;
            }
        }
        c->errors++;
        c->last_error = e;
    }
}

static inline void fdc_close(fdc_client *c) {
    if (c->fd >= 0) close(c->fd);
    c->fd = -1;
}
#endif /* FDC_NO_SOCKETS */

#endif /* FUSIOND_CLIENT_H */
