// A simulated inertial controller board for src/main.cpp, on the host.
//
// Built by tests/firmware/test_main_host.py with main.cpp, lib/fusion_wire and the stub headers in
// stubs/ (the arduino-esp32 2.0.x API main.cpp uses).  It runs the real setup() and loop() on a
// simulated clock and prints what the board would emit, one line each:
//
//   udp IP PORT HEX     a UDP datagram (Wi-Fi / Ethernet builds)
//   ser HEX             bytes written to the serial port (the serial build's SLIP frames)
//   con TEXT            a line on the USB console (Wi-Fi / Ethernet builds)
//   led MS LEVEL        a change of the status LED
//   end US              the simulated time at the end
//
// Simulated hardware:
//   - raw MPU-6050 at 0x68 at the register level on a fake I2C bus: reset, WHO_AM_I, the sample rate
//     from SMPLRT_DIV, full scales from GYRO_CONFIG / ACCEL_CONFIG, data-ready edges on its INT pin,
//     registers 0x3B..0x48 latched at each edge;
//   - DMP MPU-6050 at 0x69 at the MPU6050 library's API level (stubs/MPU6050_6Axis_MotionApps20.h):
//     a 42-byte MotionApps 2.0 packet (quaternion as 4 x int32 Q30) every 10 ms into a 1024-byte FIFO,
//     an INT edge per packet;
//   - the motion: at rest until kMoveS, then a constant rotation at kOmega rad/s about kAxis
//     (tests/firmware/test_main_host.py computes the same orientation from the stamps);
//   - Wi-Fi association / Ethernet link and DHCP after a delay, optionally failing at first.
//
// Options (argv, key=value): seconds, stall_at_ms + stall_ms (the loop does not run for stall_ms),
// wifi_fail (association attempts that never succeed), wifi_drop_at_ms + wifi_drop_ms (the link is lost
// for a while when streaming), raw_absent_ms (the raw sensor answers only
// after this), no_dmp=1 (the DMP chip is absent).
#include <math.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include <deque>
#include <string>

#include "Arduino.h"
#include "ETH.h"
#include "MPU6050_6Axis_MotionApps20.h"
#include "WiFi.h"
#include "WiFiUdp.h"
#include "Wire.h"
#include "esp_timer.h"
#include "fusion_wire.h"
#include "config.h"

void setup();
void loop();

namespace sim {

// motion (keep in step with tests/firmware/test_main_host.py)
constexpr double kMoveS = 3.0;
constexpr double kOmega = 0.8;                                 // rad/s
constexpr double kAxis[3] = {1.0 / 3, 2.0 / 3, 2.0 / 3};       // unit
constexpr double kGyroBiasLsb[3] = {40.0, -25.0, 12.0};        // zero-rate offset of the raw sensor
constexpr uint64_t kRawPhaseUs = 1234, kDmpPhaseUs = 3456;

uint64_t now_us = 1000;  // the board's clock (µs since boot)
bool in_advance = false;

// options
double opt_seconds = 6.0;
double opt_stall_at_ms = -1, opt_stall_ms = 0;
int opt_wifi_fail = 0;
double opt_wifi_drop_at_ms = -1, opt_wifi_drop_ms = 0;
double opt_raw_absent_ms = 0;
bool opt_no_dmp = false;

void (*isr[64])(void) = {};

void orientation(double t_s, double q[4]) {  // (w, x, y, z), body -> world
  double th = t_s > kMoveS ? kOmega * (t_s - kMoveS) : 0.0;
  q[0] = cos(th / 2);
  for (int i = 0; i < 3; ++i) q[i + 1] = kAxis[i] * sin(th / 2);
}

void print_hex(const uint8_t* p, size_t n) {
  for (size_t i = 0; i < n; ++i) printf("%02x", p[i]);
}

// --- raw MPU-6050 (registers) ---------------------------------------------------
struct Raw {
  uint8_t reg[128] = {};
  uint8_t ptr = 0;
  uint64_t next_edge = 0;  // 0: no data-ready interrupts
  void reset() {
    memset(reg, 0, sizeof reg);
    reg[fw::reg::PWR_MGMT_1] = 0x40;  // SLEEP
    reg[fw::reg::WHO_AM_I] = 0x68;
    next_edge = 0;
  }
  bool present() const { return now_us / 1000.0 >= opt_raw_absent_ms; }
  uint64_t period_us() const { return 1000ull * (1 + reg[fw::reg::SMPLRT_DIV]); }  // DLPF on: 1 kHz / (1 + div)
  void update_interrupts() {
    bool on = (reg[fw::reg::INT_ENABLE] & 1) && !(reg[fw::reg::PWR_MGMT_1] & 0x40);
    if (!on) next_edge = 0;
    else if (next_edge == 0) next_edge = (now_us / period_us() + 1) * period_us() + kRawPhaseUs;
  }
  void latch(uint64_t t_us) {  // a new sample in 0x3B..0x48 (big-endian int16)
    double q[4];
    orientation(t_us * 1e-6, q);
    const double w = q[0], x = q[1], y = q[2], z = q[3];
    const double up_body[3] = {2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)};  // R^T e_z
    const double lsb_g = 16384.0 / (1 << ((reg[fw::reg::ACCEL_CONFIG] >> 3) & 3));
    const double lsb_dps[4] = {131.0, 65.5, 32.8, 16.4};
    const double s_g = lsb_dps[(reg[fw::reg::GYRO_CONFIG] >> 3) & 3];
    const double rate = t_us * 1e-6 > kMoveS ? kOmega : 0.0;
    int16_t v[7];
    for (int i = 0; i < 3; ++i) v[i] = static_cast<int16_t>(lround(up_body[i] * lsb_g));  // specific force +1 g up
    v[3] = static_cast<int16_t>(lround((25.0 - 36.53) * 340));                               // 25 degC
    for (int i = 0; i < 3; ++i)
      v[4 + i] = static_cast<int16_t>(lround(rate * kAxis[i] * 180.0 / M_PI * s_g + kGyroBiasLsb[i]));
    for (int i = 0; i < 7; ++i) {
      reg[fw::reg::ACCEL_XOUT_H + 2 * i] = static_cast<uint8_t>(static_cast<uint16_t>(v[i]) >> 8);
      reg[fw::reg::ACCEL_XOUT_H + 2 * i + 1] = static_cast<uint8_t>(v[i] & 0xFF);
    }
    reg[fw::reg::INT_STATUS] |= 0x01;
  }
} raw;

// --- DMP MPU-6050 (library API) -----------------------------------------------------
struct Dmp {
  bool enabled = false;
  uint64_t next = 0;
  std::deque<uint8_t> fifo;
  bool overflow = false;
  void produce(uint64_t t_us) {
    double q[4];
    orientation(t_us * 1e-6, q);
    uint8_t pkt[fw::kDmpPacketSize] = {};
    for (int i = 0; i < 4; ++i) {
      int32_t v = static_cast<int32_t>(llround(q[i] * 1073741824.0));  // Q30
      if (q[i] >= 1.0) v = 0x40000000;
      for (int b = 0; b < 4; ++b) pkt[4 * i + b] = static_cast<uint8_t>(static_cast<uint32_t>(v) >> (24 - 8 * b));
    }
    for (size_t i = 16; i < 40; ++i) pkt[i] = static_cast<uint8_t>(i * 7);  // gyro / accel words: unused
    if (fifo.size() + sizeof pkt > 1024) {  // the chip drops the oldest bytes and flags FIFO_OFLOW
      overflow = true;
      for (size_t i = 0; i < sizeof pkt; ++i) fifo.pop_front();
    }
    fifo.insert(fifo.end(), pkt, pkt + sizeof pkt);
  }
} dmp;

void advance_to(uint64_t t) {
  if (in_advance) {
    if (t > now_us) now_us = t;
    return;
  }
  in_advance = true;
  for (;;) {
    uint64_t ev = t + 1;
    if (raw.next_edge && raw.next_edge < ev) ev = raw.next_edge;
    if (dmp.enabled && dmp.next < ev) ev = dmp.next;
    if (ev > t) break;
    now_us = ev;
    if (raw.next_edge == ev) {
      raw.latch(ev);
      raw.next_edge += raw.period_us();
      if (isr[FW_RAW_INT_PIN]) isr[FW_RAW_INT_PIN]();
    }
    if (dmp.enabled && dmp.next == ev) {
      dmp.produce(ev);
      dmp.next += 10000;
      if (isr[FW_DMP_INT_PIN]) isr[FW_DMP_INT_PIN]();
    }
  }
  if (t > now_us) now_us = t;
  in_advance = false;
}

// --- network --------------------------------------------------------------------------
int wifi_attempts = 0;
uint64_t wifi_begin_us = 0;
bool eth_started = false;
uint64_t eth_begin_us = 0;

}  // namespace sim

// --- the Arduino API ------------------------------------------------------------------------
HardwareSerial Serial;
TwoWire Wire;
WiFiClass WiFi;
ETHClass ETH;

void pinMode(uint8_t, uint8_t) {}
void digitalWrite(uint8_t pin, uint8_t val) {
  if (static_cast<int>(pin) == FW_STATUS_LED_PIN) printf("led %llu %d\n", (unsigned long long)(sim::now_us / 1000), val ? 1 : 0);
}
void attachInterrupt(uint8_t pin, void (*fn)(void), int) { sim::isr[pin & 63] = fn; }
void noInterrupts() {}
void interrupts() {}
unsigned long millis() { return static_cast<unsigned long>(sim::now_us / 1000); }
unsigned long micros() { return static_cast<unsigned long>(sim::now_us); }
void delay(uint32_t ms) { sim::advance_to(sim::now_us + 1000ull * ms); }
int64_t esp_timer_get_time() { return static_cast<int64_t>(sim::now_us); }

bool IPAddress::fromString(const char* s) {
  unsigned a, b, c, d;
  char tail;
  if (sscanf(s, "%u.%u.%u.%u%c", &a, &b, &c, &d, &tail) != 4 || a > 255 || b > 255 || c > 255 || d > 255) return false;
  *this = IPAddress(a, b, c, d);
  return true;
}

void HardwareSerial::begin(unsigned long) {}
size_t HardwareSerial::write(const uint8_t* buf, size_t n) {
  printf("ser ");
  sim::print_hex(buf, n);
  printf("\n");
  sim::advance_to(sim::now_us + n * 10 * 1000000ull / 921600);  // 10 bits per byte on the wire
  return n;
}
size_t HardwareSerial::println(const char* s) {
  printf("con %s\n", s);
  return strlen(s) + 2;
}

// I2C: one write transaction sets the register pointer (and writes the following bytes)
static uint8_t g_tx_addr = 0, g_tx[32], g_tx_len = 0;
static uint8_t g_rx[32], g_rx_len = 0, g_rx_pos = 0;
bool TwoWire::begin(int, int, uint32_t) {
  sim::raw.reset();
  return true;
}
void TwoWire::beginTransmission(uint8_t address) {
  g_tx_addr = address;
  g_tx_len = 0;
}
size_t TwoWire::write(uint8_t data) {
  if (g_tx_len >= sizeof g_tx) return 0;
  g_tx[g_tx_len++] = data;
  return 1;
}
uint8_t TwoWire::endTransmission(bool) {
  sim::advance_to(sim::now_us + 25ull * (g_tx_len + 1));  // ~25 µs per byte at 400 kHz
  if (g_tx_addr != 0x68 || !sim::raw.present()) return 2;  // address NACK
  if (g_tx_len == 0) return 0;
  sim::raw.ptr = g_tx[0] & 0x7F;
  for (uint8_t i = 1; i < g_tx_len; ++i) {
    uint8_t r = sim::raw.ptr++ & 0x7F;
    if (r == fw::reg::PWR_MGMT_1 && (g_tx[i] & 0x80)) {
      sim::raw.reset();
      continue;
    }
    sim::raw.reg[r] = g_tx[i];
  }
  sim::raw.update_interrupts();
  return 0;
}
uint8_t TwoWire::requestFrom(uint8_t address, uint8_t size) {
  sim::advance_to(sim::now_us + 25ull * (size + 1));
  g_rx_len = g_rx_pos = 0;
  if (address != 0x68 || !sim::raw.present() || size > sizeof g_rx) return 0;
  for (uint8_t i = 0; i < size; ++i) {
    uint8_t r = sim::raw.ptr++ & 0x7F;
    g_rx[g_rx_len++] = sim::raw.reg[r];
    if (r == fw::reg::INT_STATUS) sim::raw.reg[r] = 0;
  }
  sim::raw.reg[fw::reg::INT_STATUS] = 0;  // INT_RD_CLEAR: any read clears it
  return size;
}
int TwoWire::read() { return g_rx_pos < g_rx_len ? g_rx[g_rx_pos++] : -1; }

// Wi-Fi: association takes 1.5 s; the first opt_wifi_fail attempts never associate
bool WiFiClass::mode(wifi_mode_t) { return true; }
bool WiFiClass::setSleep(bool) { return true; }
bool WiFiClass::setAutoReconnect(bool) { return true; }
wl_status_t WiFiClass::begin(const char*, const char*) {
  ++sim::wifi_attempts;
  sim::wifi_begin_us = sim::now_us;
  return WL_DISCONNECTED;
}
wl_status_t WiFiClass::status() {
  if (sim::wifi_attempts == 0 || sim::wifi_attempts <= sim::opt_wifi_fail) return WL_DISCONNECTED;
  double ms = sim::now_us / 1000.0;
  if (sim::opt_wifi_drop_at_ms >= 0 && ms >= sim::opt_wifi_drop_at_ms && ms < sim::opt_wifi_drop_at_ms + sim::opt_wifi_drop_ms)
    return WL_CONNECTION_LOST;  // the access point went away for a while (the driver reconnects by itself)
  return sim::now_us - sim::wifi_begin_us >= 1500000 ? WL_CONNECTED : WL_DISCONNECTED;
}
bool WiFiClass::disconnect(bool, bool) { return true; }
IPAddress WiFiClass::localIP() { return status() == WL_CONNECTED ? IPAddress(192, 168, 1, 77) : IPAddress(); }

// Ethernet: link 1 s after begin, a DHCP address 0.8 s later
bool ETHClass::begin(uint8_t, int, int, int, eth_phy_type_t, eth_clock_mode_t, bool) {
  sim::eth_started = true;
  sim::eth_begin_us = sim::now_us;
  return true;
}
bool ETHClass::linkUp() { return sim::eth_started && sim::now_us - sim::eth_begin_us >= 1000000; }
IPAddress ETHClass::localIP() {
  return sim::eth_started && sim::now_us - sim::eth_begin_us >= 1800000 ? IPAddress(192, 168, 1, 78) : IPAddress();
}

uint8_t WiFiUDP::begin(uint16_t) { return 1; }
int WiFiUDP::beginPacket(IPAddress ip, uint16_t port) {
  ip_ = ip;
  port_ = port;
  len_ = 0;
  return 1;
}
size_t WiFiUDP::write(const uint8_t* buffer, size_t size) {
  if (len_ + size > sizeof buf_) return 0;
  memcpy(buf_ + len_, buffer, size);
  len_ += size;
  return size;
}
int WiFiUDP::endPacket() {
  printf("udp %u.%u.%u.%u %u ", ip_[0], ip_[1], ip_[2], ip_[3], port_);
  sim::print_hex(buf_, len_);
  printf("\n");
  sim::advance_to(sim::now_us + 60);
  return 1;
}

// the DMP chip behind the MPU6050 library's API
void MPU6050_6Axis_MotionApps20::initialize() {}
bool MPU6050_6Axis_MotionApps20::testConnection() { return address_ == 0x69 && !sim::opt_no_dmp; }
uint8_t MPU6050_6Axis_MotionApps20::dmpInitialize() {
  sim::advance_to(sim::now_us + 400000);  // the image upload takes a while
  return sim::opt_no_dmp ? 1 : 0;
}
void MPU6050_6Axis_MotionApps20::setDMPEnabled(bool enabled) {
  sim::dmp.enabled = enabled;
  sim::dmp.next = (sim::now_us / 10000 + 1) * 10000 + sim::kDmpPhaseUs;
}
uint8_t MPU6050_6Axis_MotionApps20::getIntStatus() {
  sim::advance_to(sim::now_us + 50);
  uint8_t s = static_cast<uint8_t>((sim::dmp.overflow ? 0x10 : 0) | 0x02);  // FIFO_OFLOW_INT, DMP_INT
  sim::dmp.overflow = false;  // reading INT_STATUS clears it
  return s;
}
uint16_t MPU6050_6Axis_MotionApps20::getFIFOCount() {
  sim::advance_to(sim::now_us + 75);
  return static_cast<uint16_t>(sim::dmp.fifo.size());
}
void MPU6050_6Axis_MotionApps20::resetFIFO() {
  sim::dmp.fifo.clear();
  sim::dmp.overflow = false;
}
void MPU6050_6Axis_MotionApps20::getFIFOBytes(uint8_t* data, uint8_t length) {
  sim::advance_to(sim::now_us + 25ull * (length + 1));
  for (uint8_t i = 0; i < length; ++i) {
    data[i] = sim::dmp.fifo.empty() ? 0 : sim::dmp.fifo.front();
    if (!sim::dmp.fifo.empty()) sim::dmp.fifo.pop_front();
  }
}
uint16_t MPU6050_6Axis_MotionApps20::dmpGetFIFOPacketSize() { return static_cast<uint16_t>(fw::kDmpPacketSize); }

int main(int argc, char** argv) {
  for (int i = 1; i < argc; ++i) {
    std::string kv = argv[i];
    size_t eq = kv.find('=');
    std::string k = kv.substr(0, eq), v = eq == std::string::npos ? "1" : kv.substr(eq + 1);
    double x = atof(v.c_str());
    if (k == "seconds") sim::opt_seconds = x;
    else if (k == "stall_at_ms") sim::opt_stall_at_ms = x;
    else if (k == "stall_ms") sim::opt_stall_ms = x;
    else if (k == "wifi_fail") sim::opt_wifi_fail = static_cast<int>(x);
    else if (k == "wifi_drop_at_ms") sim::opt_wifi_drop_at_ms = x;
    else if (k == "wifi_drop_ms") sim::opt_wifi_drop_ms = x;
    else if (k == "raw_absent_ms") sim::opt_raw_absent_ms = x;
    else if (k == "no_dmp") sim::opt_no_dmp = x != 0;
    else {
      fprintf(stderr, "sim_board: unknown option %s\n", k.c_str());
      return 2;
    }
  }
  const uint64_t end_us = static_cast<uint64_t>(sim::opt_seconds * 1e6);
  bool stalled = false;
  setup();
  while (sim::now_us < end_us) {
    if (!stalled && sim::opt_stall_at_ms >= 0 && sim::now_us >= sim::opt_stall_at_ms * 1000) {
      stalled = true;
      sim::advance_to(sim::now_us + static_cast<uint64_t>(sim::opt_stall_ms * 1000));  // interrupts, no loop
    }
    loop();
    sim::advance_to(sim::now_us + 100);  // the rest of a loop pass
  }
  printf("end %llu\n", (unsigned long long)sim::now_us);
  return 0;
}
