/*
 * clicker_host.c - host-side driver for testing clicker_packet.c with gcc (not firmware).
 *
 * Reads one command per line on stdin, writes one answer line on stdout:
 *   sha  <hex|->                                   -> hex SHA-256
 *   hmac <keyhex|-> <msghex|->                      -> hex HMAC-SHA256
 *   enc  <keyhex> dev seq time_ms buttons jx jy batt -> hex datagram, or ERR
 *   joy  raw centre half_range dead_counts          -> the int16 deflection
 * "-" stands for zero bytes. Used by tests/test_clicker_c_codec.py.
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "../clicker_packet.h"

#define MAX_BYTES 4096

static int unhex(const char *s, uint8_t *out, size_t *len)
{
    size_t n = strlen(s), i;
    if (strcmp(s, "-") == 0) {
        *len = 0;
        return 0;
    }
    if (n % 2 != 0 || n / 2 > MAX_BYTES) return -1;
    for (i = 0; i < n / 2; i++) {
        unsigned v;
        if (sscanf(s + 2 * i, "%2x", &v) != 1) return -1;
        out[i] = (uint8_t)v;
    }
    *len = n / 2;
    return 0;
}

static void puthex(const uint8_t *p, size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) printf("%02x", p[i]);
    printf("\n");
}

int main(void)
{
    static char line[4 * MAX_BYTES + 64];
    static char a[2 * MAX_BYTES + 8], b[2 * MAX_BYTES + 8];
    static uint8_t x[MAX_BYTES], y[MAX_BYTES];
    uint8_t out[64];
    while (fgets(line, sizeof line, stdin) != NULL) {
        size_t nx, ny;
        if (strncmp(line, "sha ", 4) == 0) {
            if (sscanf(line + 4, "%8200s", a) != 1 || unhex(a, x, &nx) != 0) goto bad;
            clicker_sha256(x, nx, out);
            puthex(out, 32);
        } else if (strncmp(line, "hmac ", 5) == 0) {
            if (sscanf(line + 5, "%8200s %8200s", a, b) != 2) goto bad;
            if (unhex(a, x, &nx) != 0 || unhex(b, y, &ny) != 0) goto bad;
            clicker_hmac_sha256(x, nx, y, ny, out);
            puthex(out, 32);
        } else if (strncmp(line, "enc ", 4) == 0) {
            long dev, btn, jx, jy, batt;
            unsigned long seq, t;
            clicker_state_t st;
            if (sscanf(line + 4, "%8200s %ld %lu %lu %ld %ld %ld %ld", a, &dev, &seq, &t, &btn, &jx,
                       &jy, &batt) != 8)
                goto bad;
            if (unhex(a, x, &nx) != 0) goto bad;
            st.device_id = (uint16_t)dev;
            st.seq = (uint32_t)seq;
            st.time_ms = (uint32_t)t;
            st.buttons = (uint8_t)btn;
            st.joy_x = (int16_t)jx;
            st.joy_y = (int16_t)jy;
            st.battery = (uint8_t)batt;
            if (clicker_encode(&st, x, nx, out) != CLICKER_DATAGRAM_SIZE) {
                printf("ERR\n");
            } else {
                puthex(out, CLICKER_DATAGRAM_SIZE);
            }
        } else if (strncmp(line, "joy ", 4) == 0) {
            long raw, centre, half, dead;
            if (sscanf(line + 4, "%ld %ld %ld %ld", &raw, &centre, &half, &dead) != 4) goto bad;
            printf("%d\n", (int)clicker_joy_from_adc((int32_t)raw, (int32_t)centre, (int32_t)half, (int32_t)dead));
        } else {
            goto bad;
        }
        fflush(stdout);
        continue;
    bad:
        printf("BAD\n");
        fflush(stdout);
    }
    return 0;
}
