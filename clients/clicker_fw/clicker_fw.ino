// clicker_fw.ino - ramsd clicker firmware for the Arduino Nano 33 IoT (SAMD21 + NINA-W102).
//
// Reads a 2-axis joystick (A0, A1) around a centre calibrated at boot and a button (D2 to GND,
// debounced), and sends the state as an authenticated UDP datagram (see README.md) to the
// daemon: every 20 ms (50 Hz) and at once on a change (at most every 5 ms). Reconnects to Wi-Fi
// by itself. The datagram and its HMAC-SHA256 come from clicker_packet.c (host-tested with gcc).
//
// Needs the board core "Arduino SAMD Boards", and the libraries WiFiNINA and FlashStorage.
// It is NOT built in this repository's CI (no board core here); only clicker_packet.c is.
#include <FlashStorage.h>
#include <WiFiNINA.h>
#include <WiFiUdp.h>

#include "clicker_packet.h"
#include "secrets.h"  // from secrets.h.example

static const int PIN_X = A0, PIN_Y = A1, PIN_BUTTON = 2;
static const uint16_t LOCAL_PORT = 7302;
static const uint32_t PERIOD_MS = 20, MIN_GAP_MS = 5, DEBOUNCE_MS = 20, WIFI_RETRY_MS = 5000;
static const int32_t HALF_RANGE = 1900, DEAD_COUNTS = 12;  // 12-bit ADC counts

static const uint8_t KEY[] = DEVICE_KEY;
static const IPAddress DAEMON(DAEMON_IP);
static WiFiUDP udp;
FlashStorage(seq_block_store, uint32_t);

static int32_t centre_x, centre_y;
static uint32_t seq_block, seq_low = 0x10000;  // forces a new block at the first send
static bool button = false, raw_button = false;
static uint32_t raw_changed_at = 0, last_sent_at = 0, last_wifi_try = 0;
static clicker_state_t last = {};

// The daemon drops any seq not above the last it accepted, also across our reboots: the upper
// 16 bits are a block counter kept in flash and bumped at boot and every 65536 datagrams.
static uint32_t next_seq() {
  if (seq_low > 0xFFFF) {
    seq_block = (seq_block_store.read() + 1) & 0xFFFF;  // erased flash reads 0xFFFFFFFF -> 0
    seq_block_store.write(seq_block);
    seq_low = 0;
  }
  return (seq_block << 16) | seq_low++;
}

static int32_t average(int pin) {
  int32_t sum = 0;
  for (int i = 0; i < 64; i++) sum += analogRead(pin);
  return sum / 64;
}

static void wifi_keepalive() {
  if (WiFi.status() == WL_CONNECTED) return;
  uint32_t now = millis();
  if (last_wifi_try != 0 && now - last_wifi_try < WIFI_RETRY_MS) return;
  last_wifi_try = now;
  if (WiFi.begin(WIFI_SSID, WIFI_PASS) == WL_CONNECTED) udp.begin(LOCAL_PORT);
}

void setup() {
  pinMode(PIN_BUTTON, INPUT_PULLUP);
  analogReadResolution(12);
  centre_x = average(PIN_X);  // the stick must rest at its centre at power-up
  centre_y = average(PIN_Y);
  wifi_keepalive();
}

void loop() {
  wifi_keepalive();
  uint32_t now = millis();
  bool r = digitalRead(PIN_BUTTON) == LOW;
  if (r != raw_button) {
    raw_button = r;
    raw_changed_at = now;
  }
  if (now - raw_changed_at >= DEBOUNCE_MS) button = raw_button;

  clicker_state_t st = {};
  st.device_id = DEVICE_ID;
  st.time_ms = now;
  st.buttons = button ? CLICKER_BUTTON_PRESS : 0;
  st.joy_x = clicker_joy_from_adc(analogRead(PIN_X), centre_x, HALF_RANGE, DEAD_COUNTS);
  st.joy_y = clicker_joy_from_adc(analogRead(PIN_Y), centre_y, HALF_RANGE, DEAD_COUNTS);
  st.battery = CLICKER_BATTERY_UNKNOWN;  // no fuel gauge on this board

  bool changed = st.buttons != last.buttons || st.joy_x != last.joy_x || st.joy_y != last.joy_y;
  uint32_t since = now - last_sent_at;
  if (WiFi.status() != WL_CONNECTED || !(since >= PERIOD_MS || (changed && since >= MIN_GAP_MS)))
    return;
  uint8_t out[CLICKER_DATAGRAM_SIZE];
  st.seq = next_seq();
  if (clicker_encode(&st, KEY, sizeof KEY, out) == CLICKER_DATAGRAM_SIZE) {
    udp.beginPacket(DAEMON, DAEMON_PORT);
    udp.write(out, sizeof out);
    udp.endPacket();
  }
  last = st;
  last_sent_at = now;
}
