// fusion_wire implementation; see fusion_wire.h.
#include "fusion_wire.h"

#include <math.h>
#include <string.h>

namespace fw {

// ---------------------------------------------------------------------------
// MessagePack

Writer writer(uint8_t* buf, size_t cap) { return Writer{buf, cap, 0, true}; }

static void put_byte(Writer& w, uint8_t b) {
  if (w.len >= w.cap) {
    w.ok = false;
    return;
  }
  w.buf[w.len++] = b;
}

static void put_be(Writer& w, uint64_t x, int bytes) {
  for (int i = bytes - 1; i >= 0; --i) put_byte(w, static_cast<uint8_t>(x >> (8 * i)));
}

void put_map(Writer& w, uint8_t n) { put_byte(w, static_cast<uint8_t>(0x80 | (n & 0x0F))); }
void put_array(Writer& w, uint8_t n) { put_byte(w, static_cast<uint8_t>(0x90 | (n & 0x0F))); }
void put_nil(Writer& w) { put_byte(w, 0xC0); }

void put_str(Writer& w, const char* s) {
  size_t n = strlen(s);
  if (n > 31) {
    w.ok = false;
    return;
  }
  put_byte(w, static_cast<uint8_t>(0xA0 | n));
  for (size_t i = 0; i < n; ++i) put_byte(w, static_cast<uint8_t>(s[i]));
}

void put_uint(Writer& w, uint64_t x) {
  if (x < 0x80) {
    put_byte(w, static_cast<uint8_t>(x));  // positive fixint
  } else if (x <= 0xFF) {
    put_byte(w, 0xCC);
    put_be(w, x, 1);
  } else if (x <= 0xFFFF) {
    put_byte(w, 0xCD);
    put_be(w, x, 2);
  } else if (x <= 0xFFFFFFFFull) {
    put_byte(w, 0xCE);
    put_be(w, x, 4);
  } else {
    put_byte(w, 0xCF);
    put_be(w, x, 8);
  }
}

void put_f32(Writer& w, float x) {
  uint32_t bits;
  memcpy(&bits, &x, sizeof bits);
  put_byte(w, 0xCA);
  put_be(w, bits, 4);
}

static void put_header(Writer& w, uint8_t n_keys, const char* type, const Header& h) {
  put_map(w, n_keys);
  put_str(w, "v");
  put_uint(w, kProtocolVersion);
  put_str(w, "t");
  put_str(w, type);
  put_str(w, "dev");
  put_uint(w, h.dev);
  put_str(w, "seq");
  put_uint(w, h.seq);
  put_str(w, "ts");
  put_uint(w, h.ts);
  put_str(w, "tx");
  put_uint(w, h.tx);
}

static void put_vec(Writer& w, const char* key, const float* v, uint8_t n) {
  put_str(w, key);
  put_array(w, n);
  for (uint8_t i = 0; i < n; ++i) put_f32(w, v[i]);
}

static size_t finish(const Writer& w) { return (w.ok && w.len <= kMaxDatagram) ? w.len : 0; }

size_t encode_imu(uint8_t* out, size_t cap, const Header& h, const float a[3], const float g[3]) {
  Writer w = writer(out, cap);
  put_header(w, 8, "imu", h);
  put_vec(w, "a", a, 3);
  put_vec(w, "g", g, 3);
  return finish(w);
}

size_t encode_dmp(uint8_t* out, size_t cap, const Header& h, const float q[4]) {
  Writer w = writer(out, cap);
  put_header(w, 7, "dmp", h);
  put_vec(w, "q", q, 4);
  return finish(w);
}

// ---------------------------------------------------------------------------
// raw sensor

float accel_lsb_per_g(AccelRange r) { return 16384.0f / static_cast<float>(1u << (r & 3)); }

float gyro_lsb_per_dps(GyroRange r) {
  static const float lsb[4] = {131.0f, 65.5f, 32.8f, 16.4f};  // datasheet table 6.1
  return lsb[r & 3];
}

static int16_t be16(const uint8_t* p) { return static_cast<int16_t>(static_cast<uint16_t>((p[0] << 8) | p[1])); }

static int32_t be32(const uint8_t* p) {
  return static_cast<int32_t>((static_cast<uint32_t>(p[0]) << 24) | (static_cast<uint32_t>(p[1]) << 16) |
                              (static_cast<uint32_t>(p[2]) << 8) | static_cast<uint32_t>(p[3]));
}

RawSample parse_raw(const uint8_t regs[14]) {
  RawSample s;
  for (int i = 0; i < 3; ++i) s.accel[i] = be16(regs + 2 * i);
  s.temp = be16(regs + 6);
  for (int i = 0; i < 3; ++i) s.gyro[i] = be16(regs + 8 + 2 * i);
  return s;
}

// float32 of x rounded toward zero, so a full-scale reading (-32768 LSB at +-16 g = -156.9064 m/s^2)
// never exceeds the decoder's full-scale limit after rounding (costs at most one ulp).
static float f32_toward_zero(double x) {
  float f = static_cast<float>(x);
  if (fabs(static_cast<double>(f)) > fabs(x)) f = nextafterf(f, 0.0f);
  return f;
}

void raw_to_si(const RawSample& s, AccelRange ar, GyroRange gr, const float gyro_bias_lsb[3], float a[3], float g[3]) {
  const double ka = kGravity / accel_lsb_per_g(ar);          // m/s^2 per LSB
  const double kg = (kPi / 180.0) / gyro_lsb_per_dps(gr);   // rad/s per LSB
  for (int i = 0; i < 3; ++i) {
    a[i] = f32_toward_zero(s.accel[i] * ka);                               // a = raw / S_a * g0
    g[i] = f32_toward_zero((s.gyro[i] - double(gyro_bias_lsb[i])) * kg);   // w = (raw - b) / S_g * pi/180
  }
}

float raw_temperature_c(int16_t raw) { return raw / 340.0f + 36.53f; }

bool remap_axes(const float in[3], const int8_t map[3], float out[3]) {
  float tmp[3];
  for (int i = 0; i < 3; ++i) {
    int m = map[i];
    int k = (m < 0 ? -m : m) - 1;
    if (k < 0 || k > 2) return false;
    tmp[i] = m < 0 ? -in[k] : in[k];
  }
  for (int i = 0; i < 3; ++i) out[i] = tmp[i];
  return true;
}

GyroBias gyro_bias(uint32_t samples) {
  GyroBias b{};
  b.target = samples;
  b.ready = samples == 0;
  return b;
}

void gyro_bias_add(GyroBias& b, const RawSample& s) {
  if (b.ready) return;
  for (int i = 0; i < 3; ++i) b.sum[i] += s.gyro[i];
  if (++b.count >= b.target) {
    for (int i = 0; i < 3; ++i) b.bias_lsb[i] = static_cast<float>(double(b.sum[i]) / b.count);  // b = mean(raw)
    b.ready = true;
  }
}

size_t raw_config(uint16_t rate_hz, uint8_t dlpf_cfg, AccelRange ar, GyroRange gr, RegWrite* out, size_t cap,
                  float* achieved_hz) {
  if (dlpf_cfg > 7 || rate_hz == 0 || cap < 8) return 0;
  const uint32_t base = (dlpf_cfg == 0 || dlpf_cfg == 7) ? 8000u : 1000u;  // gyro output rate, Hz
  if (base % rate_hz != 0 || base / rate_hz > 256) return 0;               // need an exact integer divider
  const uint8_t div = static_cast<uint8_t>(base / rate_hz - 1);            // rate = base / (1 + div)
  size_t n = 0;
  out[n++] = {reg::PWR_MGMT_1, 0x01};                       // wake, clock = PLL with X gyro
  out[n++] = {reg::CONFIG, static_cast<uint8_t>(dlpf_cfg)}; // EXT_SYNC off, DLPF_CFG
  out[n++] = {reg::SMPLRT_DIV, div};
  out[n++] = {reg::GYRO_CONFIG, static_cast<uint8_t>((gr & 3) << 3)};   // FS_SEL in bits 4:3
  out[n++] = {reg::ACCEL_CONFIG, static_cast<uint8_t>((ar & 3) << 3)};  // AFS_SEL in bits 4:3
  out[n++] = {reg::USER_CTRL, 0x00};                        // FIFO off: registers are read on data-ready
  out[n++] = {reg::INT_PIN_CFG, 0x10};                      // active high, push-pull, 50 us pulse, INT_RD_CLEAR
  out[n++] = {reg::INT_ENABLE, 0x01};                       // DATA_RDY_EN
  if (achieved_hz) *achieved_hz = static_cast<float>(base) / (1.0f + div);
  return n;
}

// ---------------------------------------------------------------------------
// DMP

static bool normalise(double q[4], float out[4]) {
  double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  if (!(fabs(n - 1.0) <= 0.05)) return false;
  for (int i = 0; i < 4; ++i) out[i] = static_cast<float>(q[i] / n);  // q / |q|
  return true;
}

bool dmp_quaternion(const uint8_t packet[kDmpPacketSize], float q[4]) {
  double v[4];
  for (int i = 0; i < 4; ++i) v[i] = be32(packet + 4 * i) / 1073741824.0;  // Q30: int32 / 2^30
  return normalise(v, q);
}

bool dmp_quaternion_hi16(const uint8_t packet[kDmpPacketSize], float q[4]) {
  double v[4];
  for (int i = 0; i < 4; ++i) v[i] = be16(packet + 4 * i) / 16384.0;  // high 16 bits of Q30 / 2^14
  return normalise(v, q);
}

// ---------------------------------------------------------------------------
// SLIP

size_t slip_encode(const uint8_t* in, size_t n, uint8_t* out, size_t cap) {
  size_t k = 0;
  auto put = [&](uint8_t b) -> bool {
    if (k >= cap) return false;
    out[k++] = b;
    return true;
  };
  if (!put(kSlipEnd)) return 0;  // leading END flushes line noise at the receiver
  for (size_t i = 0; i < n; ++i) {
    bool ok = in[i] == kSlipEnd   ? (put(kSlipEsc) && put(kSlipEscEnd))
              : in[i] == kSlipEsc ? (put(kSlipEsc) && put(kSlipEscEsc))
                                  : put(in[i]);
    if (!ok) return 0;
  }
  return put(kSlipEnd) ? k : 0;
}

SlipDecoder slip_decoder(uint8_t* buf, size_t cap) { return SlipDecoder{buf, cap, 0, false, false}; }

size_t slip_feed(SlipDecoder& d, uint8_t b) {
  if (b == kSlipEnd) {
    size_t n = d.overflow ? 0 : d.len;
    d.len = 0;
    d.esc = false;
    d.overflow = false;
    return n;
  }
  if (b == kSlipEsc) {
    d.esc = true;
    return 0;
  }
  if (d.esc) {
    b = b == kSlipEscEnd ? kSlipEnd : b == kSlipEscEsc ? kSlipEsc : b;  // protocol violation: keep the byte
    d.esc = false;
  }
  if (d.len >= d.cap) {
    d.overflow = true;
    return 0;
  }
  d.buf[d.len++] = b;
  return 0;
}

// ---------------------------------------------------------------------------
// serial frames

uint16_t crc16_ccitt(const uint8_t* p, size_t n, uint16_t crc) {
  for (size_t i = 0; i < n; ++i) {
    crc = static_cast<uint16_t>(crc ^ (static_cast<uint16_t>(p[i]) << 8));
    for (int b = 0; b < 8; ++b)  // MSB first, poly x^16 + x^12 + x^5 + 1
      crc = static_cast<uint16_t>((crc & 0x8000) ? ((crc << 1) ^ 0x1021) : (crc << 1));
  }
  return crc;
}

size_t serial_frame(const uint8_t* body, size_t n, uint8_t* out, size_t cap) {
  if (n == 0 || n > kMaxDatagram) return 0;
  uint8_t tmp[kMaxDatagram + kCrcSize];
  memcpy(tmp, body, n);
  uint16_t crc = crc16_ccitt(body, n);
  tmp[n] = static_cast<uint8_t>(crc >> 8);
  tmp[n + 1] = static_cast<uint8_t>(crc & 0xFF);
  return slip_encode(tmp, n + kCrcSize, out, cap);
}

size_t serial_log_frame(const char* text, uint8_t* out, size_t cap) {
  uint8_t body[kMaxDatagram];
  body[0] = kLogFrame;
  size_t n = strlen(text);
  if (n > kMaxDatagram - 1) n = kMaxDatagram - 1;
  memcpy(body + 1, text, n);
  return serial_frame(body, n + 1, out, cap);
}

size_t serial_frame_check(const uint8_t* frame, size_t n) {
  if (n <= kCrcSize) return 0;
  size_t body = n - kCrcSize;
  uint16_t want = static_cast<uint16_t>((frame[body] << 8) | frame[body + 1]);
  return crc16_ccitt(frame, body) == want ? body : 0;
}

// ---------------------------------------------------------------------------
// sequence numbers

uint32_t seq_after(uint32_t last_seq, uint64_t last_ts, uint64_t ts, uint32_t period_us) {
  uint64_t steps = 1;
  if (period_us > 0 && ts > last_ts) {
    steps = (ts - last_ts + period_us / 2) / period_us;  // round((ts - last_ts) / period)
    if (steps == 0) steps = 1;
  }
  return static_cast<uint32_t>(last_seq + steps);  // wraps at 2^32
}

// ---------------------------------------------------------------------------
// status LED

bool led_level(LedMode mode, uint8_t code, uint32_t now_ms) {
  switch (mode) {
    case kLedCalibrating:
      return (now_ms % 200) < 100;
    case kLedLinkWait:
      return (now_ms % 1000) < 500;
    case kLedRunning:
      return (now_ms % 1000) >= 100;
    case kLedFault: {
      uint32_t t = now_ms % 3000;
      return t < 400u * code && (t % 400) < 200;
    }
  }
  return false;
}

}  // namespace fw
