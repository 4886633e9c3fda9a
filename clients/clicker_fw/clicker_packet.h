/*
 * clicker_packet.h - the clicker datagram, portable C99 (no Arduino headers).
 *
 * Layout (big-endian), the same as protocol/clicker.py and README.md:
 *   0  magic "RCLK"      4
 *   4  version = 1        1
 *   5  device_id u16      2   (1..65535)
 *   7  seq u32            4   (strictly increasing)
 *  11  time_ms u32        4   (device uptime)
 *  15  buttons u8         1   (bit 0: pressed; bits 1..7 zero)
 *  16  joy_x i16          2   (-32767..32767)
 *  18  joy_y i16          2   (-32767..32767)
 *  20  battery u8         1   (0..100 %, 255 unknown)
 *  21  tag               16   HMAC-SHA256(key, bytes 0..20), first 16 bytes
 * total 37 bytes.
 *
 * SHA-256 (FIPS 180-4) and HMAC (RFC 2104) are implemented here so the firmware needs no crypto
 * library; a host test checks them against Python's hashlib/hmac and RFC 4231.
 */
#ifndef CLICKER_PACKET_H
#define CLICKER_PACKET_H

#include <stddef.h>
#include <stdint.h>

#ifdef __cplusplus
extern "C" {
#endif

#define CLICKER_MAGIC_0 0x52 /* 'R' */
#define CLICKER_MAGIC_1 0x43 /* 'C' */
#define CLICKER_MAGIC_2 0x4C /* 'L' */
#define CLICKER_MAGIC_3 0x4B /* 'K' */
#define CLICKER_VERSION 1
#define CLICKER_BODY_SIZE 21
#define CLICKER_TAG_SIZE 16
#define CLICKER_DATAGRAM_SIZE (CLICKER_BODY_SIZE + CLICKER_TAG_SIZE)
#define CLICKER_DEFAULT_PORT 7301
#define CLICKER_BUTTON_PRESS 0x01
#define CLICKER_JOY_FULL_SCALE 32767
#define CLICKER_BATTERY_UNKNOWN 255
#define CLICKER_KEY_MIN 16
#define CLICKER_KEY_MAX 64

typedef struct {
    uint16_t device_id;
    uint32_t seq;
    uint32_t time_ms;
    uint8_t buttons;
    int16_t joy_x;
    int16_t joy_y;
    uint8_t battery;
} clicker_state_t;

/* Streaming SHA-256. */
typedef struct {
    uint32_t h[8];
    uint64_t length; /* bytes hashed so far */
    uint8_t block[64];
    size_t used; /* bytes in block */
} clicker_sha256_t;

void clicker_sha256_init(clicker_sha256_t *ctx);
void clicker_sha256_update(clicker_sha256_t *ctx, const uint8_t *data, size_t len);
void clicker_sha256_final(clicker_sha256_t *ctx, uint8_t out[32]);
void clicker_sha256(const uint8_t *data, size_t len, uint8_t out[32]);

/* HMAC-SHA256 with any key length (keys over 64 bytes are hashed first, per RFC 2104). */
void clicker_hmac_sha256(const uint8_t *key, size_t key_len, const uint8_t *msg, size_t msg_len,
                         uint8_t out[32]);

/*
 * Build the datagram for `st` into `out`. Returns CLICKER_DATAGRAM_SIZE, or 0 when a field is
 * out of range (device_id 0, reserved button bits, joystick -32768, battery 101..254) or the key
 * is not 16..64 bytes: the daemon would drop such a datagram, so it is never built.
 */
size_t clicker_encode(const clicker_state_t *st, const uint8_t *key, size_t key_len,
                      uint8_t out[CLICKER_DATAGRAM_SIZE]);

/* Map a raw ADC reading to the wire's int16 deflection around a calibrated centre. */
int16_t clicker_joy_from_adc(int32_t raw, int32_t centre, int32_t half_range, int32_t dead_counts);

#ifdef __cplusplus
}
#endif

#endif /* CLICKER_PACKET_H */
