// Inertial controller firmware: two MPU-6050s on one I2C bus -> protocol v1 datagrams.
//
//   0x68 (AD0 low):  raw accel + gyro at 200 Hz, read on its data-ready interrupt  -> "imu"
//   0x69 (AD0 high): Digital Motion Processor, MotionApps 2.0 FIFO at 100 Hz        -> "dmp"
//
// Boot order: console, sensors, the gyro-bias window (the stylus rests), then the link, then
// streaming.  Samples are stamped in the interrupt handlers with esp_timer_get_time() (µs since
// boot, the controller clock; the daemon estimates its offset and drift).  Datagrams go over UDP
// (Wi-Fi or Ethernet) or, with FW_LINK_SERIAL, as CRC-checked SLIP frames over the USB serial port
// for `fusiond serial-bridge`; there, text (boot messages, errors, health) travels as log frames.
// Nothing waits without a message: every wait has a timeout, a console line and an LED pattern
// (fw::LedMode).  All encoding and conversion lives in lib/fusion_wire.
#include <Arduino.h>
#include <Wire.h>
#include <esp_timer.h>
#include <stdarg.h>
#include <stdio.h>
#include <string.h>

#include "I2Cdev.h"
#include "MPU6050_6Axis_MotionApps20.h"  // i2cdevlib, MotionApps 2.0 DMP image
#include "config.h"
#include "fusion_wire.h"

#if FW_LINK == FW_LINK_WIFI
#include <WiFi.h>
#include <WiFiUdp.h>
#elif FW_LINK == FW_LINK_ETH
#include <ETH.h>
#include <WiFiUdp.h>
#elif FW_LINK != FW_LINK_SERIAL
#error "FW_LINK must be FW_LINK_WIFI (1), FW_LINK_ETH (2) or FW_LINK_SERIAL (3)"
#endif

namespace {

constexpr uint8_t kRawAddr = 0x68;
constexpr uint8_t kDmpAddr = 0x69;
constexpr uint32_t kDmpPeriodUs = 1000000u / FW_DMP_RATE_HZ;

MPU6050 g_dmp(kDmpAddr);
fw::GyroBias g_bias = fw::gyro_bias(FW_GYRO_BIAS_SAMPLES);
const int8_t g_axis_map[3] = FW_AXIS_MAP;

// written by the ISRs
volatile int64_t g_raw_ts = 0;
volatile uint32_t g_raw_edges = 0;  // data-ready edges since boot: one per sample the sensor took
volatile int64_t g_dmp_ts = 0;
volatile bool g_dmp_ready = false;

uint32_t g_raw_seen = 0;       // g_raw_edges at the last serviced sample
uint32_t g_seq_origin = 0;     // g_raw_edges of the last bias sample: imu seq = edges - origin - 1
uint32_t g_raw_missed = 0;     // samples taken but not read (loop too slow); they show as seq gaps
uint32_t g_imu_sent = 0, g_dmp_sent = 0;
uint32_t g_dmp_seq = 0;
uint64_t g_dmp_last_ts = 0;
bool g_dmp_any = false;
uint32_t g_i2c_errors = 0, g_fifo_overflows = 0, g_dmp_rejects = 0, g_send_errors = 0, g_unsent = 0;
bool g_dmp_ok = false;
bool g_link_up = false;
uint32_t g_last_edge_ms = 0;

fw::LedMode g_led_mode = fw::kLedCalibrating;
uint8_t g_led_code = 0;

#if FW_LINK == FW_LINK_WIFI || FW_LINK == FW_LINK_ETH
WiFiUDP g_udp;
IPAddress g_target;
#endif

const char* link_name() {
#if FW_LINK == FW_LINK_WIFI
  return "wifi";
#elif FW_LINK == FW_LINK_ETH
  return "ethernet";
#else
  return "serial";
#endif
}

void IRAM_ATTR on_raw_ready() {
  g_raw_ts = esp_timer_get_time();  // sampling instant ~ data-ready edge (plus the DLPF group delay)
  g_raw_edges = g_raw_edges + 1;
}

void IRAM_ATTR on_dmp_ready() {
  g_dmp_ts = esp_timer_get_time();
  g_dmp_ready = true;
}

// One text line: the USB console in network builds; a log frame (never a datagram) on the serial link.
void log_line(const char* text) {
#if FW_LINK == FW_LINK_SERIAL
  uint8_t frame[fw::kMaxSerialFrame];
  size_t k = fw::serial_log_frame(text, frame, sizeof frame);
  if (k) Serial.write(frame, k);
#else
  Serial.println(text);
#endif
}

void say(const char* fmt, ...) __attribute__((format(printf, 1, 2)));
void say(const char* fmt, ...) {
  char line[200];
  va_list ap;
  va_start(ap, fmt);
  vsnprintf(line, sizeof line, fmt, ap);
  va_end(ap);
  log_line(line);
}

void led_update() {
#if FW_STATUS_LED_PIN >= 0
  static int last = -1;
  int level = fw::led_level(g_led_mode, g_led_code, millis()) ? HIGH : LOW;
  if (level != last) digitalWrite(FW_STATUS_LED_PIN, level);
  last = level;
#endif
}

void set_led(fw::LedMode mode, uint8_t code = 0) {
  g_led_mode = mode;
  g_led_code = code;
  led_update();
}

bool write_reg(uint8_t addr, uint8_t reg, uint8_t value) {
  Wire.beginTransmission(addr);
  Wire.write(reg);
  Wire.write(value);
  return Wire.endTransmission() == 0;
}

bool read_regs(uint8_t addr, uint8_t reg, uint8_t* buf, uint8_t n) {
  Wire.beginTransmission(addr);
  Wire.write(reg);
  if (Wire.endTransmission(false) != 0) return false;
  if (Wire.requestFrom(addr, n) != n) return false;
  for (uint8_t i = 0; i < n; ++i) buf[i] = static_cast<uint8_t>(Wire.read());
  return true;
}

void send(const uint8_t* data, size_t n) {
  if (n == 0) return;
  if (!g_link_up) {  // taken while the link is not up yet: counted, the seq still advances
    ++g_unsent;
    return;
  }
#if FW_LINK == FW_LINK_SERIAL
  uint8_t frame[fw::kMaxSerialFrame];
  size_t k = fw::serial_frame(data, n, frame, sizeof frame);  // SLIP(datagram + CRC-16)
  if (k == 0 || Serial.write(frame, k) != k) ++g_send_errors;
#else
  if (!g_udp.beginPacket(g_target, FW_TARGET_PORT) || g_udp.write(data, n) != n || !g_udp.endPacket()) ++g_send_errors;
#endif
}

bool setup_raw() {
  if (!write_reg(kRawAddr, fw::reg::PWR_MGMT_1, 0x80)) return false;  // DEVICE_RESET
  delay(100);
  uint8_t who = 0;
  if (!read_regs(kRawAddr, fw::reg::WHO_AM_I, &who, 1) || (who & 0x7E) != 0x68) return false;
  fw::RegWrite writes[16];
  float hz = 0;
  size_t n = fw::raw_config(FW_RAW_RATE_HZ, FW_RAW_DLPF, FW_ACCEL_RANGE, FW_GYRO_RANGE, writes, 16, &hz);
  if (n == 0) return false;  // FW_RAW_RATE_HZ is not 1 kHz / integer
  for (size_t i = 0; i < n; ++i)
    if (!write_reg(kRawAddr, writes[i].reg, writes[i].value)) return false;
  uint8_t status;
  read_regs(kRawAddr, fw::reg::INT_STATUS, &status, 1);  // clear a pending interrupt
  return true;
}

bool setup_dmp() {
  g_dmp.initialize();
  if (!g_dmp.testConnection()) return false;
  if (g_dmp.dmpInitialize() != 0) return false;  // uploads the MotionApps 2.0 image
  g_dmp.setDMPEnabled(true);
  g_dmp.getIntStatus();
  return g_dmp.dmpGetFIFOPacketSize() == fw::kDmpPacketSize;
}

// Read the newest raw sample if there is one.  Every data-ready edge is a sample taken: the imu seq
// advances by the number of edges, so samples the loop was too slow to read show as a seq gap.
void service_raw() {
  noInterrupts();
  uint32_t edges = g_raw_edges;
  int64_t ts = g_raw_ts;
  interrupts();
  if (edges == g_raw_seen) return;
  g_raw_missed += edges - g_raw_seen - 1;
  g_raw_seen = edges;
  g_last_edge_ms = millis();
  uint8_t regs[14];
  if (!read_regs(kRawAddr, fw::reg::ACCEL_XOUT_H, regs, sizeof regs)) {  // the read also clears INT
    ++g_i2c_errors;
    return;
  }
  fw::RawSample s = fw::parse_raw(regs);
  if (!g_bias.ready) {
    fw::gyro_bias_add(g_bias, s);  // the stylus rests during the bias window (setup)
    g_seq_origin = edges;
    return;
  }
  float a[3], g[3];
  fw::raw_to_si(s, FW_ACCEL_RANGE, FW_GYRO_RANGE, g_bias.bias_lsb, a, g);
  fw::remap_axes(a, g_axis_map, a);
  fw::remap_axes(g, g_axis_map, g);
  uint8_t buf[fw::kMaxDatagram];
  fw::Header h{FW_DEV, edges - g_seq_origin - 1, static_cast<uint64_t>(ts), static_cast<uint64_t>(esp_timer_get_time())};
  size_t n = fw::encode_imu(buf, sizeof buf, h, a, g);
  send(buf, n);
  if (n && g_link_up) ++g_imu_sent;
}

// One DMP packet per call, so that a backlog (after a stall) never holds up the next raw sample.
void service_dmp() {
  static uint16_t pending = 0;  // packets in the FIFO, the newest stamped newest_ts
  static int64_t newest_ts = 0;
  if (!g_dmp_ok) return;
  noInterrupts();
  bool ready = g_dmp_ready;
  int64_t ts = g_dmp_ts;
  g_dmp_ready = false;
  interrupts();
  if (ready) {
    uint8_t status = g_dmp.getIntStatus();
    uint16_t count = g_dmp.getFIFOCount();
    if ((status & 0x10) || count >= 1024) {  // FIFO_OFLOW_INT: packets are no longer aligned
      g_dmp.resetFIFO();
      ++g_fifo_overflows;
      pending = 0;
      return;  // the packets lost show as a seq gap (fw::seq_after)
    }
    pending = count / fw::kDmpPacketSize;
    newest_ts = ts;
  }
  if (pending == 0) return;
  uint8_t pkt[fw::kDmpPacketSize];
  g_dmp.getFIFOBytes(pkt, fw::kDmpPacketSize);
  --pending;
  float q[4];
  if (!fw::dmp_quaternion(pkt, q)) {  // misaligned packet: start over
    ++g_dmp_rejects;
    g_dmp.resetFIFO();
    pending = 0;
    return;
  }
  // older packets in a backlog were produced one DMP period apart before the newest
  uint64_t t_k = static_cast<uint64_t>(newest_ts - static_cast<int64_t>(pending) * kDmpPeriodUs);
  if (g_dmp_any) g_dmp_seq = fw::seq_after(g_dmp_seq, g_dmp_last_ts, t_k, kDmpPeriodUs);
  g_dmp_any = true;
  g_dmp_last_ts = t_k;
  if (!g_bias.ready) return;  // the streams start together, after the bias window
  uint8_t buf[fw::kMaxDatagram];
  fw::Header h{FW_DEV, g_dmp_seq, t_k, static_cast<uint64_t>(esp_timer_get_time())};
  size_t n = fw::encode_dmp(buf, sizeof buf, h, q);
  send(buf, n);
  if (n && g_link_up) ++g_dmp_sent;
}

// Everything that must keep running while the firmware waits for something.
void pump() {
  service_raw();
  service_dmp();
  led_update();
}

void wait_ms(uint32_t ms) {
  uint32_t t0 = millis();
  while (millis() - t0 < ms) {
    pump();
    delay(1);
  }
}

void start_raw_sensor() {
  for (uint32_t attempt = 1; !setup_raw(); ++attempt) {
    set_led(fw::kLedFault, fw::kFaultRawSensor);
    say("fusiond-fw: ERROR raw MPU-6050 at 0x68 not answering (attempt %lu; check AD0 low, SDA %d / SCL %d, 3.3 V); retrying in 2 s",
         static_cast<unsigned long>(attempt), FW_I2C_SDA, FW_I2C_SCL);
    wait_ms(2000);
  }
  say("fusiond-fw: raw MPU-6050 at 0x68 ready, %d Hz, INT on GPIO %d", FW_RAW_RATE_HZ, FW_RAW_INT_PIN);
}

// The gyro-bias window: at power-up, before the link, the stylus resting.
void calibrate_gyro_bias() {
  if (g_bias.ready) {
    say("fusiond-fw: gyro bias disabled (FW_GYRO_BIAS_SAMPLES 0)");
    return;
  }
  say("fusiond-fw: gyro bias: keep the stylus still for %lu ms", 1000ul * FW_GYRO_BIAS_SAMPLES / FW_RAW_RATE_HZ);
  set_led(fw::kLedCalibrating);
  g_last_edge_ms = millis();
  while (!g_bias.ready) {
    pump();
    if (millis() - g_last_edge_ms > FW_DATA_READY_TIMEOUT_MS) {
      set_led(fw::kLedFault, fw::kFaultNoDataReady);
      say("fusiond-fw: ERROR no data-ready interrupt from the raw MPU-6050 on GPIO %d for %d ms; setting it up again",
           FW_RAW_INT_PIN, FW_DATA_READY_TIMEOUT_MS);
      start_raw_sensor();
      set_led(fw::kLedCalibrating);
      g_last_edge_ms = millis();
    }
    delay(1);
  }
  g_raw_missed = 0;  // counted from here on
  say("fusiond-fw: gyro bias done: %.1f %.1f %.1f LSB from %lu samples", g_bias.bias_lsb[0], g_bias.bias_lsb[1],
       g_bias.bias_lsb[2], static_cast<unsigned long>(g_bias.count));
}

#if FW_LINK == FW_LINK_WIFI || FW_LINK == FW_LINK_ETH
void log_ip(const char* what, const IPAddress& ip) {
  say("fusiond-fw: %s up, address %u.%u.%u.%u; sending to %s:%d", what, ip[0], ip[1], ip[2], ip[3], FW_TARGET_IP,
       FW_TARGET_PORT);
}

bool link_connected() {
#if FW_LINK == FW_LINK_WIFI
  return WiFi.status() == WL_CONNECTED;
#else
  return ETH.linkUp() && !(ETH.localIP() == IPAddress(0, 0, 0, 0));
#endif
}

void config_fault(const char* what) {  // a build setting is missing: say so every 5 s, forever
  set_led(fw::kLedFault, fw::kFaultConfig);
  for (;;) {
    say("fusiond-fw: ERROR %s", what);
    wait_ms(FW_HEALTH_MS);
  }
}
#endif

void setup_link() {
#if FW_LINK == FW_LINK_SERIAL
  g_link_up = true;  // the port is open since boot
  say("fusiond-fw: streaming on the serial link, %d baud, CRC-16 SLIP frames", FW_SERIAL_BAUD);
#else
  if (!g_target.fromString(FW_TARGET_IP)) config_fault("FW_TARGET_IP is not an IPv4 address (set FUSIOND_HOST at build time)");
  set_led(fw::kLedLinkWait);
#if FW_LINK == FW_LINK_WIFI
  if (strlen(FW_WIFI_SSID) == 0) config_fault("FW_WIFI_SSID is empty (set FUSIOND_WIFI_SSID at build time)");
  WiFi.mode(WIFI_STA);
  WiFi.setSleep(false);  // modem sleep adds 100 ms latency spikes
  WiFi.setAutoReconnect(true);
  for (uint32_t attempt = 1;; ++attempt) {
    say("fusiond-fw: connecting to Wi-Fi '%s' (attempt %lu, %d s timeout)", FW_WIFI_SSID,
         static_cast<unsigned long>(attempt), FW_LINK_TIMEOUT_MS / 1000);
    WiFi.begin(FW_WIFI_SSID, FW_WIFI_PASS);
    uint32_t t0 = millis();
    while (!link_connected() && millis() - t0 < FW_LINK_TIMEOUT_MS) wait_ms(50);
    if (link_connected()) break;
    say("fusiond-fw: Wi-Fi '%s' not connected after %d s (status %d); retrying", FW_WIFI_SSID,
         FW_LINK_TIMEOUT_MS / 1000, static_cast<int>(WiFi.status()));
    WiFi.disconnect();
    wait_ms(500);
  }
  log_ip("Wi-Fi", WiFi.localIP());
#else
  say("fusiond-fw: starting Ethernet (LAN8720 at PHY address %d, MDC %d, MDIO %d, power %d)", FW_ETH_PHY_ADDR,
       FW_ETH_MDC_PIN, FW_ETH_MDIO_PIN, FW_ETH_POWER_PIN);
  for (uint32_t attempt = 1; !ETH.begin(FW_ETH_PHY_ADDR, FW_ETH_POWER_PIN, FW_ETH_MDC_PIN, FW_ETH_MDIO_PIN,
                                        ETH_PHY_LAN8720, ETH_CLOCK_GPIO0_IN);
       ++attempt) {
    say("fusiond-fw: ERROR ETH.begin failed (attempt %lu): no LAN8720 answering; retrying in 2 s",
         static_cast<unsigned long>(attempt));
    wait_ms(2000);
  }
  for (uint32_t waited = 0; !link_connected();) {  // the driver keeps trying; we keep saying so
    wait_ms(50);
    waited += 50;
    if (waited % FW_LINK_TIMEOUT_MS == 0)
      say("fusiond-fw: Ethernet: %s after %lu s; still waiting", ETH.linkUp() ? "no DHCP address" : "no link (cable?)",
           static_cast<unsigned long>(waited / 1000));
  }
  log_ip("Ethernet", ETH.localIP());
#endif
  g_udp.begin(FW_TARGET_PORT);
  g_link_up = true;
#endif
  set_led(g_dmp_ok ? fw::kLedRunning : fw::kLedFault, g_dmp_ok ? 0 : fw::kFaultDmp);
}

void watch_link() {
#if FW_LINK == FW_LINK_WIFI || FW_LINK == FW_LINK_ETH
  static uint32_t last = 0;
  if (millis() - last < 500) return;
  last = millis();
  bool up = link_connected();
  if (up != g_link_up) {
    say("fusiond-fw: %s link %s", link_name(), up ? "back" : "lost; samples are counted and not sent until it is back");
    g_link_up = up;
    if (up) set_led(g_dmp_ok ? fw::kLedRunning : fw::kLedFault, g_dmp_ok ? 0 : fw::kFaultDmp);
    else set_led(fw::kLedLinkWait);
  }
#endif
}

void health() {
  static uint32_t last = 0;
  if (millis() - last < FW_HEALTH_MS) return;
  last = millis();
  say("fusiond-fw: imu %lu dmp %lu missed %lu unsent %lu i2c_err %lu fifo_oflow %lu dmp_rej %lu send_err %lu",
       static_cast<unsigned long>(g_imu_sent), static_cast<unsigned long>(g_dmp_sent),
       static_cast<unsigned long>(g_raw_missed), static_cast<unsigned long>(g_unsent),
       static_cast<unsigned long>(g_i2c_errors), static_cast<unsigned long>(g_fifo_overflows),
       static_cast<unsigned long>(g_dmp_rejects), static_cast<unsigned long>(g_send_errors));
}

}  // namespace

void setup() {
#if FW_STATUS_LED_PIN >= 0
  pinMode(FW_STATUS_LED_PIN, OUTPUT);
#endif
  set_led(fw::kLedCalibrating);
#if FW_LINK == FW_LINK_SERIAL
  Serial.begin(FW_SERIAL_BAUD);
#else
  Serial.begin(115200);
#endif
  say("fusiond-fw: boot, stylus %d, link %s, I2C SDA %d SCL %d", FW_DEV, link_name(), FW_I2C_SDA, FW_I2C_SCL);
  if (!Wire.begin(FW_I2C_SDA, FW_I2C_SCL, FW_I2C_HZ)) say("fusiond-fw: ERROR Wire.begin failed");
  g_dmp_ok = setup_dmp();  // first: its image upload takes a while, and the raw sensor is not running yet
  if (g_dmp_ok) {
    pinMode(FW_DMP_INT_PIN, INPUT);
    attachInterrupt(digitalPinToInterrupt(FW_DMP_INT_PIN), on_dmp_ready, RISING);
    say("fusiond-fw: DMP MPU-6050 at 0x69 ready, %d Hz, INT on GPIO %d", FW_DMP_RATE_HZ, FW_DMP_INT_PIN);
  } else {
    say("fusiond-fw: ERROR DMP MPU-6050 at 0x69 failed to start (check AD0 high); sending imu only");
  }
  pinMode(FW_RAW_INT_PIN, INPUT);
  attachInterrupt(digitalPinToInterrupt(FW_RAW_INT_PIN), on_raw_ready, RISING);
  start_raw_sensor();
  calibrate_gyro_bias();
  setup_link();
  say("fusiond-fw: running");
}

void loop() {
  pump();
  watch_link();
  health();
  if (millis() - g_last_edge_ms > FW_DATA_READY_TIMEOUT_MS) {
    set_led(fw::kLedFault, fw::kFaultNoDataReady);
    say("fusiond-fw: ERROR no data-ready interrupt for %d ms; setting the raw MPU-6050 up again", FW_DATA_READY_TIMEOUT_MS);
    start_raw_sensor();
    g_last_edge_ms = millis();
    set_led(g_dmp_ok ? fw::kLedRunning : fw::kLedFault, g_dmp_ok ? 0 : fw::kFaultDmp);
  }
}
