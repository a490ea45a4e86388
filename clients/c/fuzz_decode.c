/* fuzz_decode.c -- the decoder's harness: reads datagrams from stdin, each as a 4-byte little-endian
 * length then the bytes, decodes each with fdc_decode_pose and fdc_decode_ack, prints one result code per
 * line ("pose <code>" and "ack <code>").  Build with -fsanitize=address,undefined (tests/clients).
 * With "--bench N" it decodes the first datagram N times and prints the ns per decode.
 */
#define _POSIX_C_SOURCE 200809L
#include "fusiond_client.h"

#include <stdio.h>
#include <stdlib.h>
#include <time.h>

int main(int argc, char **argv) {
    long bench = argc > 2 && strcmp(argv[1], "--bench") == 0 ? atol(argv[2]) : 0;
    unsigned char hdr[4];
    while (fread(hdr, 1, 4, stdin) == 4) {
        size_t n = (size_t)hdr[0] | (size_t)hdr[1] << 8 | (size_t)hdr[2] << 16 | (size_t)hdr[3] << 24;
        unsigned char *buf = malloc(n ? n : 1);  /* exactly n bytes: ASan sees any read past the end */
        if (!buf || fread(buf, 1, n, stdin) != n) { free(buf); return 2; }
        fdc_pose p;
        if (bench) {
            volatile int sink = 0;
            struct timespec a, b;
            clock_gettime(CLOCK_MONOTONIC, &a);
            for (long i = 0; i < bench; i++) sink += fdc_decode_pose(buf, n, &p);
            clock_gettime(CLOCK_MONOTONIC, &b);
            printf("%.1f\n", ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / bench);
            free(buf);
            return sink == 0 ? 0 : 3;
        }
        int lease = 0;
        uint8_t ck[FDC_MAX_COOKIE];
        size_t ckl = 0;
        int e = fdc_decode_pose(buf, n, &p);
        int f = fdc_decode_ack(buf, n, &lease, ck, &ckl);
        if (e == FDC_OK)
            printf("pose 0 %d %u %.6f %.6f %.6f %.6f\n", p.dev, p.imu_seq, p.p[0], p.p[1], p.p[2], p.ps);
        else
            printf("pose %d\n", e);
        printf("ack %d %d %zu\n", f, lease, ckl);
        free(buf);
    }
    return 0;
}
