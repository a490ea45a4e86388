/* example_haptic.c -- a 1 kHz haptic loop that reads fusiond poses without ever blocking.
 *
 *   cc -std=c99 -O2 -o example_haptic clients/c/example_haptic.c -lm
 *   ./example_haptic [HOST [PORT [SECONDS]]]      (default 127.0.0.1 47810, run forever)
 *
 * Every millisecond: take every waiting pose (fdc_poll), compute a force from the newest one (here a
 * stand-in: a spring towards the origin, softened when the pose is uncertain, ps), sleep to the next
 * period.  Once a second it prints the newest pose's age (now - ts, us) and the counts; at the end
 * "received N poses ...".
 */
#define _POSIX_C_SOURCE 200809L
#include "fusiond_client.h"

#include <stdio.h>
#include <stdlib.h>
#include <time.h>

int main(int argc, char **argv) {
    const char *host = argc > 1 ? argv[1] : "127.0.0.1";
    int port = argc > 2 ? atoi(argv[2]) : 47810;
    double seconds = argc > 3 ? atof(argv[3]) : 0.0;
    fdc_client c;
    if (fdc_open(&c, host, port, FDC_ALL_STYLUSES) != FDC_OK) {
        perror("fdc_open");
        return 1;
    }
    struct timespec next;
    clock_gettime(CLOCK_MONOTONIC, &next);
    uint64_t start = fdc_now_us(), last_print = start, max_age = 0;
    fdc_pose pose, newest;
    int have = 0;
    double force[3] = {0, 0, 0};
    for (long tick = 0;; tick++) {
        uint64_t now = fdc_now_us();
        while (fdc_poll(&c, now, &pose) == 1) {
            newest = pose;
            have = 1;
        }
        if (have) {
            double k = 0.2;  /* N/mm, scaled down by the position's uncertainty */
            if (!isnan(newest.ps) && newest.ps > 0.3) k *= 0.3 / newest.ps;
            for (int i = 0; i < 3; i++) force[i] = -k * newest.p[i];
            uint64_t age = now > newest.ts ? now - newest.ts : 0;
            if (age > max_age) max_age = age;
        }
        if (now - last_print >= 1000000u) {
            last_print = now;
            if (have)
                printf("t=%.1fs poses=%llu age_us=%lld max_age_us=%llu ps=%.3fmm F=(%.2f %.2f %.2f)\n",
                       (now - start) / 1e6, (unsigned long long)c.poses, (long long)(now - newest.ts),
                       (unsigned long long)max_age, newest.ps, force[0], force[1], force[2]);
            else
                printf("t=%.1fs no pose yet (leased %d)\n", (now - start) / 1e6, c.leased);
            fflush(stdout);
            max_age = 0;
        }
        if (seconds > 0 && now - start >= (uint64_t)(seconds * 1e6)) break;
        next.tv_nsec += 1000000;  /* 1 kHz */
        if (next.tv_nsec >= 1000000000L) { next.tv_nsec -= 1000000000L; next.tv_sec++; }
        clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
    }
    printf("received %llu poses, %llu acks, %llu errors\n", (unsigned long long)c.poses,
           (unsigned long long)c.acks, (unsigned long long)c.errors);
    fdc_close(&c);
    return 0;
}
