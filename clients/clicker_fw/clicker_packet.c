/*
 * clicker_packet.c - clicker datagram encoder with self-contained SHA-256 / HMAC-SHA256.
 * Portable C99: no Arduino headers, no allocation, no libc beyond <string.h>.
 */
#include "clicker_packet.h"

#include <string.h>

/* ---- SHA-256, FIPS 180-4 ------------------------------------------------------------------ */

static const uint32_t K256[64] = {
    0x428a2f98u, 0x71374491u, 0xb5c0fbcfu, 0xe9b5dba5u, 0x3956c25bu, 0x59f111f1u, 0x923f82a4u,
    0xab1c5ed5u, 0xd807aa98u, 0x12835b01u, 0x243185beu, 0x550c7dc3u, 0x72be5d74u, 0x80deb1feu,
    0x9bdc06a7u, 0xc19bf174u, 0xe49b69c1u, 0xefbe4786u, 0x0fc19dc6u, 0x240ca1ccu, 0x2de92c6fu,
    0x4a7484aau, 0x5cb0a9dcu, 0x76f988dau, 0x983e5152u, 0xa831c66du, 0xb00327c8u, 0xbf597fc7u,
    0xc6e00bf3u, 0xd5a79147u, 0x06ca6351u, 0x14292967u, 0x27b70a85u, 0x2e1b2138u, 0x4d2c6dfcu,
    0x53380d13u, 0x650a7354u, 0x766a0abbu, 0x81c2c92eu, 0x92722c85u, 0xa2bfe8a1u, 0xa81a664bu,
    0xc24b8b70u, 0xc76c51a3u, 0xd192e819u, 0xd6990624u, 0xf40e3585u, 0x106aa070u, 0x19a4c116u,
    0x1e376c08u, 0x2748774cu, 0x34b0bcb5u, 0x391c0cb3u, 0x4ed8aa4au, 0x5b9cca4fu, 0x682e6ff3u,
    0x748f82eeu, 0x78a5636fu, 0x84c87814u, 0x8cc70208u, 0x90befffau, 0xa4506cebu, 0xbef9a3f7u,
    0xc67178f2u};

static uint32_t rotr(uint32_t x, unsigned n) { return (x >> n) | (x << (32u - n)); }

static void sha256_block(clicker_sha256_t *ctx, const uint8_t *p)
{
    uint32_t w[64];
    uint32_t a, b, c, d, e, f, g, h;
    unsigned i;
    for (i = 0; i < 16; i++) {
        w[i] = ((uint32_t)p[4 * i] << 24) | ((uint32_t)p[4 * i + 1] << 16) |
               ((uint32_t)p[4 * i + 2] << 8) | (uint32_t)p[4 * i + 3];
    }
    for (i = 16; i < 64; i++) {
        uint32_t s0 = rotr(w[i - 15], 7) ^ rotr(w[i - 15], 18) ^ (w[i - 15] >> 3);
        uint32_t s1 = rotr(w[i - 2], 17) ^ rotr(w[i - 2], 19) ^ (w[i - 2] >> 10);
        w[i] = w[i - 16] + s0 + w[i - 7] + s1;
    }
    a = ctx->h[0]; b = ctx->h[1]; c = ctx->h[2]; d = ctx->h[3];
    e = ctx->h[4]; f = ctx->h[5]; g = ctx->h[6]; h = ctx->h[7];
    for (i = 0; i < 64; i++) {
        uint32_t S1 = rotr(e, 6) ^ rotr(e, 11) ^ rotr(e, 25);
        uint32_t ch = (e & f) ^ (~e & g);
        uint32_t t1 = h + S1 + ch + K256[i] + w[i];
        uint32_t S0 = rotr(a, 2) ^ rotr(a, 13) ^ rotr(a, 22);
        uint32_t maj = (a & b) ^ (a & c) ^ (b & c);
        uint32_t t2 = S0 + maj;
        h = g; g = f; f = e; e = d + t1;
        d = c; c = b; b = a; a = t1 + t2;
    }
    ctx->h[0] += a; ctx->h[1] += b; ctx->h[2] += c; ctx->h[3] += d;
    ctx->h[4] += e; ctx->h[5] += f; ctx->h[6] += g; ctx->h[7] += h;
}

void clicker_sha256_init(clicker_sha256_t *ctx)
{
    static const uint32_t H0[8] = {0x6a09e667u, 0xbb67ae85u, 0x3c6ef372u, 0xa54ff53au,
                                   0x510e527fu, 0x9b05688cu, 0x1f83d9abu, 0x5be0cd19u};
    memcpy(ctx->h, H0, sizeof H0);
    ctx->length = 0;
    ctx->used = 0;
}

void clicker_sha256_update(clicker_sha256_t *ctx, const uint8_t *data, size_t len)
{
    ctx->length += len;
    while (len > 0) {
        size_t take = 64 - ctx->used;
        if (take > len) take = len;
        memcpy(ctx->block + ctx->used, data, take);
        ctx->used += take;
        data += take;
        len -= take;
        if (ctx->used == 64) {
            sha256_block(ctx, ctx->block);
            ctx->used = 0;
        }
    }
}

void clicker_sha256_final(clicker_sha256_t *ctx, uint8_t out[32])
{
    uint64_t bits = ctx->length * 8u;
    unsigned i;
    ctx->block[ctx->used++] = 0x80;
    if (ctx->used > 56) {
        memset(ctx->block + ctx->used, 0, 64 - ctx->used);
        sha256_block(ctx, ctx->block);
        ctx->used = 0;
    }
    memset(ctx->block + ctx->used, 0, 56 - ctx->used);
    for (i = 0; i < 8; i++) ctx->block[56 + i] = (uint8_t)(bits >> (56 - 8 * i));
    sha256_block(ctx, ctx->block);
    for (i = 0; i < 8; i++) {
        out[4 * i] = (uint8_t)(ctx->h[i] >> 24);
        out[4 * i + 1] = (uint8_t)(ctx->h[i] >> 16);
        out[4 * i + 2] = (uint8_t)(ctx->h[i] >> 8);
        out[4 * i + 3] = (uint8_t)ctx->h[i];
    }
    memset(ctx, 0, sizeof *ctx);
}

void clicker_sha256(const uint8_t *data, size_t len, uint8_t out[32])
{
    clicker_sha256_t ctx;
    clicker_sha256_init(&ctx);
    clicker_sha256_update(&ctx, data, len);
    clicker_sha256_final(&ctx, out);
}

/* ---- HMAC-SHA256, RFC 2104 ---------------------------------------------------------------- */

void clicker_hmac_sha256(const uint8_t *key, size_t key_len, const uint8_t *msg, size_t msg_len,
                         uint8_t out[32])
{
    uint8_t k0[64];
    uint8_t pad[64];
    uint8_t inner[32];
    clicker_sha256_t ctx;
    unsigned i;
    memset(k0, 0, sizeof k0);
    if (key_len > 64) {
        clicker_sha256(key, key_len, k0);
    } else if (key_len > 0) {
        memcpy(k0, key, key_len);
    }
    for (i = 0; i < 64; i++) pad[i] = (uint8_t)(k0[i] ^ 0x36);
    clicker_sha256_init(&ctx);
    clicker_sha256_update(&ctx, pad, 64);
    clicker_sha256_update(&ctx, msg, msg_len);
    clicker_sha256_final(&ctx, inner);
    for (i = 0; i < 64; i++) pad[i] = (uint8_t)(k0[i] ^ 0x5c);
    clicker_sha256_init(&ctx);
    clicker_sha256_update(&ctx, pad, 64);
    clicker_sha256_update(&ctx, inner, 32);
    clicker_sha256_final(&ctx, out);
    memset(k0, 0, sizeof k0);
    memset(pad, 0, sizeof pad);
}

/* ---- the datagram ------------------------------------------------------------------------- */

static void put_u16(uint8_t *p, uint16_t v)
{
    p[0] = (uint8_t)(v >> 8);
    p[1] = (uint8_t)v;
}

static void put_u32(uint8_t *p, uint32_t v)
{
    p[0] = (uint8_t)(v >> 24);
    p[1] = (uint8_t)(v >> 16);
    p[2] = (uint8_t)(v >> 8);
    p[3] = (uint8_t)v;
}

size_t clicker_encode(const clicker_state_t *st, const uint8_t *key, size_t key_len,
                      uint8_t out[CLICKER_DATAGRAM_SIZE])
{
    uint8_t mac[32];
    if (key_len < CLICKER_KEY_MIN || key_len > CLICKER_KEY_MAX) return 0;
    if (st->device_id == 0) return 0;
    if (st->buttons & (uint8_t)~CLICKER_BUTTON_PRESS) return 0;
    if (st->joy_x < -CLICKER_JOY_FULL_SCALE || st->joy_y < -CLICKER_JOY_FULL_SCALE) return 0;
    if (st->battery > 100 && st->battery != CLICKER_BATTERY_UNKNOWN) return 0;
    out[0] = CLICKER_MAGIC_0;
    out[1] = CLICKER_MAGIC_1;
    out[2] = CLICKER_MAGIC_2;
    out[3] = CLICKER_MAGIC_3;
    out[4] = CLICKER_VERSION;
    put_u16(out + 5, st->device_id);
    put_u32(out + 7, st->seq);
    put_u32(out + 11, st->time_ms);
    out[15] = st->buttons;
    put_u16(out + 16, (uint16_t)st->joy_x); /* two's complement, as int16 on the wire */
    put_u16(out + 18, (uint16_t)st->joy_y);
    out[20] = st->battery;
    clicker_hmac_sha256(key, key_len, out, CLICKER_BODY_SIZE, mac);
    memcpy(out + CLICKER_BODY_SIZE, mac, CLICKER_TAG_SIZE);
    return CLICKER_DATAGRAM_SIZE;
}

int16_t clicker_joy_from_adc(int32_t raw, int32_t centre, int32_t half_range, int32_t dead_counts)
{
    int32_t d = raw - centre;
    int32_t v;
    if (half_range <= 0) return 0;
    if (d <= dead_counts && d >= -dead_counts) return 0;
    v = (int32_t)(((int64_t)d * CLICKER_JOY_FULL_SCALE) / half_range); /* truncates toward 0 */
    if (v > CLICKER_JOY_FULL_SCALE) v = CLICKER_JOY_FULL_SCALE;
    if (v < -CLICKER_JOY_FULL_SCALE) v = -CLICKER_JOY_FULL_SCALE;
    return (int16_t)v;
}
