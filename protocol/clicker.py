"""The clicker datagram (UDP, default port 7301): layout constants, the one source of truth.

The hand-held clicker (an Arduino Nano 33 IoT, firmware in ``clients/clicker_fw/``) sends one
fixed-size, authenticated datagram per sample: 50 Hz, and at once when its state changes.
``devices/clicker/codec.py`` encodes and decodes it from these constants; the C codec
(``clients/clicker_fw/clicker_packet.h``) repeats them, and a host test checks both agree byte
for byte.

All integers are big-endian (network order). Offsets in bytes:

======  ====  ===========  =============================================================
offset  size  field        meaning
======  ====  ===========  =============================================================
0       4     magic        ``b"RCLK"`` (0x52 0x43 0x4C 0x4B)
4       1     version      ``1``
5       2     device_id    u16, 1..65535, selects the key in the daemon's config (0 invalid)
7       4     seq          u32, strictly increasing per device; the daemon drops any datagram
                           whose seq is not above the last one it accepted from that device
11      4     time_ms      u32, device uptime in ms (wraps after 49.7 days); informational
15      1     buttons      bit 0: the button is down; bits 1..7 reserved, must be 0
16      2     joy_x        i16, joystick x deflection, -32767..32767 (full scale = +-1.0);
                           -32768 is invalid. +x = right when the probe points away
18      2     joy_y        i16, joystick y deflection, same scale; +y = up (away from the palm)
20      1     battery      u8, charge in percent 0..100; 255 = unknown; 101..254 invalid
21      16    tag          HMAC-SHA256(key, bytes[0:21]) truncated to its first 16 bytes
======  ====  ===========  =============================================================

Total: 37 bytes. Any other length is dropped. The tag covers every byte before it (magic and
version included). Keys are per device, 16..64 bytes, and live only in the daemon's config file
and the device's firmware: a datagram never carries a key. The tag is compared in constant time.

Long press, nudge velocity, lost/found are derived by the daemon, not sent by the device.
"""

from __future__ import annotations

import struct
from typing import Final

MAGIC: Final = b"RCLK"
VERSION: Final = 1
DEFAULT_PORT: Final = 7301

BODY_FORMAT: Final = ">4sBHIIBhhB"
"""struct format of the authenticated body (everything before the tag)."""
BODY_STRUCT: Final = struct.Struct(BODY_FORMAT)
BODY_SIZE: Final = BODY_STRUCT.size  # 21
TAG_SIZE: Final = 16
"""Bytes of HMAC-SHA256 kept (of 32). 128 bits: forging one needs ~2**127 tries."""
DATAGRAM_SIZE: Final = BODY_SIZE + TAG_SIZE  # 37

OFFSET_VERSION: Final = 4
OFFSET_DEVICE_ID: Final = 5
OFFSET_SEQ: Final = 7
OFFSET_TIME_MS: Final = 11
OFFSET_BUTTONS: Final = 15
OFFSET_JOY_X: Final = 16
OFFSET_JOY_Y: Final = 18
OFFSET_BATTERY: Final = 20
OFFSET_TAG: Final = 21

BUTTON_PRESS: Final = 0x01
BUTTONS_RESERVED_MASK: Final = 0xFE

JOYSTICK_FULL_SCALE: Final = 32767
JOYSTICK_INVALID: Final = -32768

BATTERY_MAX: Final = 100
BATTERY_UNKNOWN: Final = 255

DEVICE_ID_MIN: Final = 1
DEVICE_ID_MAX: Final = 0xFFFF
SEQ_MAX: Final = 0xFFFFFFFF

KEY_MIN_BYTES: Final = 16
KEY_MAX_BYTES: Final = 64

assert BODY_SIZE == OFFSET_TAG == 21
assert DATAGRAM_SIZE == 37
