// fusion_wire: the portable half of the inertial controller firmware.
//
// Protocol v1 encoding (one MessagePack map per UDP datagram), MPU-6050 raw
// register and DMP FIFO conversions, raw-sensor register configuration, SLIP
// framing.  No Arduino, no heap, no exceptions: it compiles on the ESP32 and on
// the host, where tests/firmware/ checks its output against fusiond.protocol.
//
// Units on the wire: acceleration m/s^2 (specific force, body frame), angular
// rate rad/s, quaternion (w, x, y, z) unit, time integer microseconds.
#pragma once

#include <stddef.h>
#include <stdint.h>

namespace fw {

constexpr double kGravity = 9.80665;          // m/s^2, standard gravity (as fusiond.shared.GRAVITY)
constexpr double kPi = 3.14159265358979323846;
constexpr size_t kMaxDatagram = 1200;         // bytes, protocol limit
constexpr uint8_t kProtocolVersion = 1;

// ---------------------------------------------------------------------------
// MessagePack writer (the subset protocol v1 needs)

struct Writer {
  uint8_t* buf;
  size_t cap;
  size_t len;
  bool ok;  // false once anything did not fit; the datagram must then be dropped
};

Writer writer(uint8_t* buf, size_t cap);
void put_map(Writer& w, uint8_t n);      // n <= 15 (fixmap)
void put_array(Writer& w, uint8_t n);    // n <= 15 (fixarray)
void put_str(Writer& w, const char* s);  // strlen(s) <= 31 (fixstr)
void put_uint(Writer& w, uint64_t x);    // smallest unsigned form
void put_f32(Writer& w, float x);        // 0xca, IEEE-754 big-endian
void put_nil(Writer& w);

// ---------------------------------------------------------------------------
// Protocol v1 sensor messages.  Return the datagram length, 0 if it did not fit.

struct Header {
  uint8_t dev;   // stylus id
  uint32_t seq;  // per sender and type, +1 per message, wraps at 2^32
  uint64_t ts;   // sampling instant, µs on the controller clock
  uint64_t tx;   // controller clock at transmission, µs
};

// {"v":1,"t":"imu","dev","seq","ts","tx","a":[ax,ay,az] m/s^2,"g":[gx,gy,gz] rad/s}
size_t encode_imu(uint8_t* out, size_t cap, const Header& h, const float a[3], const float g[3]);
// {"v":1,"t":"dmp","dev","seq","ts","tx","q":[w,x,y,z]}
size_t encode_dmp(uint8_t* out, size_t cap, const Header& h, const float q[4]);

// ---------------------------------------------------------------------------
// MPU-6050 raw sensor

enum AccelRange : uint8_t { kAccel2g = 0, kAccel4g = 1, kAccel8g = 2, kAccel16g = 3 };     // AFS_SEL
enum GyroRange : uint8_t { kGyro250 = 0, kGyro500 = 1, kGyro1000 = 2, kGyro2000 = 3 };   // FS_SEL

float accel_lsb_per_g(AccelRange r);   // 16384 / 2^AFS_SEL
float gyro_lsb_per_dps(GyroRange r);   // 131, 65.5, 32.8, 16.4

// Registers 0x3B..0x48 in one burst: ACCEL_{X,Y,Z}, TEMP, GYRO_{X,Y,Z}, int16 big-endian.
struct RawSample {
  int16_t accel[3];
  int16_t temp;
  int16_t gyro[3];
};
RawSample parse_raw(const uint8_t regs[14]);

// a_i = raw_i / LSB_per_g * g0           (m/s^2)
// w_i = (raw_i - bias_i) / LSB_per_dps * pi / 180   (rad/s), bias in LSB
// Both are rounded to float32 toward zero, so saturated readings stay within full scale.
void raw_to_si(const RawSample& s, AccelRange ar, GyroRange gr, const float gyro_bias_lsb[3], float a[3], float g[3]);

// Die temperature, degC: T = raw / 340 + 36.53 (register map 4.18).
float raw_temperature_c(int16_t raw);

// Sensor axes -> stylus body axes: out[i] = sign(map[i]) * in[|map[i]| - 1], map entries in +-{1,2,3}.
bool remap_axes(const float in[3], const int8_t map[3], float out[3]);

// Mean of the first n gyro samples at rest, LSB (zero-rate offset, +-20 deg/s before calibration).
struct GyroBias {
  uint32_t target;
  uint32_t count;
  int64_t sum[3];
  float bias_lsb[3];
  bool ready;
};
GyroBias gyro_bias(uint32_t samples);
void gyro_bias_add(GyroBias& b, const RawSample& s);  // no-op once ready

// One register write of the raw sensor's configuration.
struct RegWrite {
  uint8_t reg;
  uint8_t value;
};
namespace reg {
constexpr uint8_t SMPLRT_DIV = 0x19, CONFIG = 0x1A, GYRO_CONFIG = 0x1B, ACCEL_CONFIG = 0x1C, INT_PIN_CFG = 0x37,
                  INT_ENABLE = 0x38, INT_STATUS = 0x3A, ACCEL_XOUT_H = 0x3B, USER_CTRL = 0x6A, PWR_MGMT_1 = 0x6B,
                  WHO_AM_I = 0x75;
}

// Writes that configure the raw sensor: wake on the X-gyro PLL, DLPF_CFG, sample rate divider
// (rate = 1 kHz / (1 + SMPLRT_DIV) with the DLPF on, 8 kHz / (1 + div) with DLPF_CFG 0 or 7),
// full scales, INT pin active-high push-pull cleared by any read, data-ready interrupt on.
// Returns the number of writes (0 if rate_hz cannot be reached or cap is too small);
// *achieved_hz receives the exact output rate.
size_t raw_config(uint16_t rate_hz, uint8_t dlpf_cfg, AccelRange ar, GyroRange gr, RegWrite* out, size_t cap,
                  float* achieved_hz);

// ---------------------------------------------------------------------------
// DMP (MotionApps 2.0, 42-byte FIFO packets)

constexpr size_t kDmpPacketSize = 42;

// MotionApps 2.0 packet layout: bytes 0-15 the quaternion w, x, y, z as big-endian int32 Q30
// (1.0 = 2^30), then gyro and accel words.  q_i = int32_i / 2^30, using all 32 bits (i2cdevlib's
// MotionApps 2.0 dmpGetQuaternion keeps only the high 16 bits, a 2^-14 = 6e-5 truncation), then
// renormalised so the decoder's 1e-3 unit-norm check holds.  Returns false for a packet whose norm is
// far from 1 (|n - 1| > 0.05: a desynchronised FIFO), leaving q untouched.
bool dmp_quaternion(const uint8_t packet[kDmpPacketSize], float q[4]);

// The high-16-bit variant (i2cdevlib's dmpGetQuaternion: int16 / 16384), kept for comparison only.
bool dmp_quaternion_hi16(const uint8_t packet[kDmpPacketSize], float q[4]);

// ---------------------------------------------------------------------------
// SLIP framing (RFC 1055) for the serial link: END, payload with END/ESC escaped, END.

constexpr uint8_t kSlipEnd = 0xC0, kSlipEsc = 0xDB, kSlipEscEnd = 0xDC, kSlipEscEsc = 0xDD;

size_t slip_encode(const uint8_t* in, size_t n, uint8_t* out, size_t cap);  // 0 if it does not fit

struct SlipDecoder {
  uint8_t* buf;
  size_t cap;
  size_t len;
  bool esc;
  bool overflow;  // current frame exceeded cap: it is discarded at the next END
};
SlipDecoder slip_decoder(uint8_t* buf, size_t cap);
// Feed one byte; returns the length of a completed non-empty frame (in dec.buf), else 0.
size_t slip_feed(SlipDecoder& dec, uint8_t byte);

// ---------------------------------------------------------------------------
// Serial frames (FW_LINK_SERIAL): SLIP(body + CRC), the CRC big-endian over the body.
//   body = one protocol datagram (it starts with a MessagePack fixmap byte, 0x80-0x8F), or
//   body = kLogFrame (0x00) + a text line (boot messages, errors, health), never sent on to UDP.
// fusiond serial-bridge checks the CRC first and drops (and counts) a frame whose CRC is wrong.

constexpr uint8_t kLogFrame = 0x00;
constexpr size_t kCrcSize = 2;
constexpr size_t kMaxSerialFrame = 2 * (kMaxDatagram + kCrcSize) + 2;  // every byte escaped, two ENDs

// CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final xor ("123456789" -> 0x29B1).
uint16_t crc16_ccitt(const uint8_t* p, size_t n, uint16_t crc = 0xFFFF);
// Frame a body: returns the framed length, 0 if it does not fit (or n > kMaxDatagram).
size_t serial_frame(const uint8_t* body, size_t n, uint8_t* out, size_t cap);
// Frame a log line (truncated to fit a datagram).
size_t serial_log_frame(const char* text, uint8_t* out, size_t cap);
// A de-framed frame (body + CRC): the body length if the CRC matches, else 0.
size_t serial_frame_check(const uint8_t* frame, size_t n);

// ---------------------------------------------------------------------------
// Sequence numbers that count samples taken, sent or not.

// The DMP's seq for a packet stamped ts after one stamped last_ts with last_seq: a stall or a FIFO reset
// that lost packets shows as a gap.  seq = last_seq + max(1, round((ts - last_ts) / period_us)).
uint32_t seq_after(uint32_t last_seq, uint64_t last_ts, uint64_t ts, uint32_t period_us);

// ---------------------------------------------------------------------------
// Status LED (FW_STATUS_LED_PIN): what the board is doing, from the pattern alone.

enum LedMode : uint8_t {
  kLedCalibrating = 0,  // 5 Hz blink (100 ms on, 100 ms off): gyro bias window, keep the stylus still
  kLedLinkWait = 1,     // 1 Hz blink (500 ms on, 500 ms off): waiting for Wi-Fi / Ethernet
  kLedRunning = 2,      // on, dark 100 ms once a second (heartbeat: a frozen LED is a stalled loop)
  kLedFault = 3,        // `code` flashes (200 ms on, 200 ms off), then dark, repeating every 3 s
};
// Fault codes (the number of flashes).
constexpr uint8_t kFaultRawSensor = 1;   // raw MPU-6050 (0x68) not answering: retried every 2 s
constexpr uint8_t kFaultNoDataReady = 2; // raw sensor configured but no data-ready interrupts
constexpr uint8_t kFaultDmp = 3;         // DMP MPU-6050 (0x69) did not start: running, imu only
constexpr uint8_t kFaultConfig = 4;      // a build setting is missing (FW_WIFI_SSID, FW_TARGET_IP)
bool led_level(LedMode mode, uint8_t code, uint32_t now_ms);

}  // namespace fw
