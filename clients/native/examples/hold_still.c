/*
 * hold_still: one trainee holds its handle still for a few seconds through the C ABI.
 *
 *   cc -o hold_still hold_still.c -I../include -L$TARGET/release -lcocarry
 *   LD_LIBRARY_PATH=$TARGET/release ./hold_still tcp/127.0.0.1:7447 demo trainee1 2 [90]
 *
 * The optional fifth argument is the periodic wrench rate (Hz) the Join asks for (0, the default:
 * the session's). Prints one JSON object: the join and the wrench rate it granted, the last wrench,
 * the round-trip figures, and what a bad pose and a bad rate (NaNs) return. Exit 0 on success, 1 with the library's message on stderr otherwise.
 */
#define _POSIX_C_SOURCE 199309L
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

#include "cocarry.h"

static int check(CocarryStatus s, const char *what) {
    if (s == COCARRY_OK) return 0;
    char msg[1024];
    cocarry_last_message(msg, sizeof msg, NULL);
    fprintf(stderr, "%s: %s: %s\n", what, cocarry_status_name(s), msg);
    return 1;
}

int main(int argc, char **argv) {
    const char *connect = argc > 1 ? argv[1] : "tcp/127.0.0.1:7447";
    const char *session = argc > 2 ? argv[2] : "demo";
    const char *trainee = argc > 3 ? argv[3] : "trainee1";
    double seconds = argc > 4 ? atof(argv[4]) : 2.0;
    double wrench_rate_hz = argc > 5 ? atof(argv[5]) : 0.0;

    CocarryClient *client = NULL;
    if (check(cocarry_open(session, trainee, connect, NULL, 0, &client), "open")) return 1;
    /* nothing granted before an accepted Join; a NaN rate is refused here, never sent */
    double granted_hz = 0.0;
    uint32_t every_ticks = 0;
    CocarryStatus before_join = cocarry_granted_wrench_rate(client, &granted_hz, &every_ticks);
    CocarryStatus rate_nan = cocarry_set_wrench_rate(client, NAN);
    if (check(cocarry_set_wrench_rate(client, wrench_rate_hz), "wrench rate")) { cocarry_close(client); return 1; }
    if (check(cocarry_join(client, 5000), "join")) { cocarry_close(client); return 1; }
    if (check(cocarry_granted_wrench_rate(client, &granted_hz, &every_ticks), "granted wrench rate")) { cocarry_close(client); return 1; }

    CocarryPose pose = {{0.0, 0.0, 1.0}, {1.0, 0.0, 0.0, 0.0}, 1};
    struct timespec period = {0, 11111111}; /* 90 Hz */
    int frames = (int)(seconds * 90.0);
    uint64_t seq = 0;
    for (int i = 0; i < frames; i++) {
        if (check(cocarry_publish_pose(client, &pose, &seq), "publish")) { cocarry_close(client); return 1; }
        CocarryWrench w; /* non-blocking: the newest wrench, or COCARRY_NO_DATA */
        (void)cocarry_latest_wrench(client, &w);
        nanosleep(&period, NULL);
    }
    CocarryWrench w;
    if (check(cocarry_wait_wrench(client, seq, 2000, &w), "wait for the last answer")) { cocarry_close(client); return 1; }

    /* a NaN never leaves the client: the local check answers with the server's code in its message */
    CocarryPose bad = pose;
    bad.position.x = NAN;
    CocarryStatus bad_status = cocarry_publish_pose(client, &bad, NULL);
    char bad_msg[512];
    cocarry_last_message(bad_msg, sizeof bad_msg, NULL);
    for (char *c = bad_msg; *c; c++) if (*c == '"' || *c == '\\') *c = '\'';

    CocarryLatency lat;
    if (check(cocarry_latency(client, &lat), "latency")) { cocarry_close(client); return 1; }
    printf("{\"trainee\": \"%s\", \"sent\": %llu, \"last_seq\": %llu, \"answers_seq\": %llu, \"status\": %d, "
           "\"force\": [%.6f, %.6f, %.6f], \"torque\": [%.6f, %.6f, %.6f], \"saturation\": %u, "
           "\"answered\": %llu, \"p50_ms\": %.4f, \"p99_ms\": %.4f, \"max_ms\": %.4f, "
           "\"nan_status\": %d, \"nan_status_name\": \"%s\", \"nan_message\": \"%s\", "
           "\"wrench_rate_hz_asked\": %.6f, \"wrench_rate_hz\": %.9f, \"wrench_every_ticks\": %u, "
           "\"granted_before_join_status\": %d, \"rate_nan_status\": %d}\n",
           trainee, (unsigned long long)lat.poses_sent, (unsigned long long)seq, (unsigned long long)w.answers_seq,
           w.status, w.force.x, w.force.y, w.force.z, w.torque.x, w.torque.y, w.torque.z, w.saturation,
           (unsigned long long)lat.count, lat.p50_ms, lat.p99_ms, lat.max_ms,
           (int)bad_status, cocarry_status_name(bad_status), bad_msg,
           wrench_rate_hz, granted_hz, (unsigned)every_ticks, (int)before_join, (int)rate_nan);
    return check(cocarry_close(client), "close");
}
