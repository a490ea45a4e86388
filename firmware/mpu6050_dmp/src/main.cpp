// Inertial controller firmware: two MPU-6050s on one I2C bus -> protocol v1 datagrams.
//
//   0x68 (AD0 low):  raw accel + gyro at 200 Hz, read on its data-ready interrupt  -> "imu"
//   0x69 (AD0 high): Digital Motion Processor, MotionApps 2.0 FIFO at 100 Hz        -> "dmp"
//
// Samples are stamped in the interrupt handlers with esp_timer_get_time() (µs since boot,
// the controller clock; the daemon estimates its offset and drift).  Datagrams go over UDP
// (Wi-Fi or Ethernet) or, with FW_LINK_SERIAL, SLIP-framed over the USB serial port for
// `fusiond serial-bridge`.  All encoding and conversion lives in lib/fusion_wire.
#include <Arduino.h>
#include <Wire.h>
#include <esp_timer.h>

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
#endif

namespace {

constexpr uint8_t kRawAddr = 0x68;
constexpr uint8_t kDmpAddr = 0x69;
constexpr uint32_t kDmpPeriodUs = 1000000u / FW_DMP_RATE_HZ;

MPU6050 g_dmp(kDmpAddr);
fw::GyroBias g_bias = fw::gyro_bias(FW_GYRO_BIAS_SAMPLES);
const int8_t g_axis_map[3] = FW_AXIS_MAP;

volatile int64_t g_raw_ts = 0;
volatile bool g_raw_ready = false;
volatile uint32_t g_raw_missed = 0;  // data-ready edges not serviced before the next one
volatile int64_t g_dmp_ts = 0;
volatile bool g_dmp_ready = false;

uint32_t g_imu_seq = 0, g_dmp_seq = 0;
uint32_t g_i2c_errors = 0, g_fifo_overflows = 0, g_dmp_rejects = 0, g_send_errors = 0;
bool g_dmp_ok = false;

#if FW_LINK == FW_LINK_WIFI || FW_LINK == FW_LINK_ETH
WiFiUDP g_udp;
IPAddress g_target;
#endif

void IRAM_ATTR on_raw_ready() {
  int64_t t = esp_timer_get_time();  // sampling instant ~ data-ready edge (plus the DLPF group delay)
  if (g_raw_ready) g_raw_missed = g_raw_missed + 1;
  g_raw_ts = t;
  g_raw_ready = true;
}

void IRAM_ATTR on_dmp_ready() {
  g_dmp_ts = esp_timer_get_time();
  g_dmp_ready = true;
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
#if FW_LINK == FW_LINK_SERIAL
  uint8_t frame[fw::kMaxSerialFrame];
  size_t k = fw::serial_frame(data, n, frame, sizeof frame);  // SLIP(datagram + CRC-16)
  if (k == 0 || Serial.write(frame, k) != k) ++g_send_errors;
#else
  if (!g_udp.beginPacket(g_target, FW_TARGET_PORT) || g_udp.write(data, n) != n || !g_udp.endPacket()) ++g_send_errors;
#endif
}

void log_line(const char* msg) {
#if FW_LINK != FW_LINK_SERIAL  // the serial port carries SLIP frames only
  Serial.println(msg);
#else
  (void)msg;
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

void setup_link() {
#if FW_LINK == FW_LINK_SERIAL
  Serial.begin(FW_SERIAL_BAUD);
#else
  Serial.begin(115200);
  if (!g_target.fromString(FW_TARGET_IP)) log_line("fusiond-fw: FW_TARGET_IP is not an IPv4 address");
#if FW_LINK == FW_LINK_WIFI
  WiFi.mode(WIFI_STA);
  WiFi.setSleep(false);  // modem sleep adds 100 ms latency spikes
  WiFi.begin(FW_WIFI_SSID, FW_WIFI_PASS);
  while (WiFi.status() != WL_CONNECTED) delay(100);
#else
  ETH.begin(FW_ETH_PHY_ADDR, FW_ETH_POWER_PIN, FW_ETH_MDC_PIN, FW_ETH_MDIO_PIN, ETH_PHY_LAN8720, ETH_CLOCK_GPIO0_IN);
  while (ETH.localIP() == IPAddress(0, 0, 0, 0)) delay(100);
#endif
  g_udp.begin(FW_TARGET_PORT);
#endif
}

void service_raw() {
  noInterrupts();
  bool ready = g_raw_ready;
  int64_t ts = g_raw_ts;
  g_raw_ready = false;
  interrupts();
  if (!ready) return;
  uint8_t regs[14];
  if (!read_regs(kRawAddr, fw::reg::ACCEL_XOUT_H, regs, sizeof regs)) {  // the read also clears INT
    ++g_i2c_errors;
    return;
  }
  fw::RawSample s = fw::parse_raw(regs);
  if (!g_bias.ready) {
    fw::gyro_bias_add(g_bias, s);  // the stylus must rest during the first FW_GYRO_BIAS_SAMPLES samples
    return;
  }
  float a[3], g[3];
  fw::raw_to_si(s, FW_ACCEL_RANGE, FW_GYRO_RANGE, g_bias.bias_lsb, a, g);
  fw::remap_axes(a, g_axis_map, a);
  fw::remap_axes(g, g_axis_map, g);
  uint8_t buf[fw::kMaxDatagram];
  fw::Header h{FW_DEV, g_imu_seq++, static_cast<uint64_t>(ts), static_cast<uint64_t>(esp_timer_get_time())};
  send(buf, fw::encode_imu(buf, sizeof buf, h, a, g));
}

void service_dmp() {
  if (!g_dmp_ok) return;
  noInterrupts();
  bool ready = g_dmp_ready;
  int64_t ts = g_dmp_ts;
  g_dmp_ready = false;
  interrupts();
  if (!ready) return;
  uint8_t status = g_dmp.getIntStatus();
  uint16_t count = g_dmp.getFIFOCount();
  if ((status & 0x10) || count >= 1024) {  // FIFO_OFLOW_INT: packets are no longer aligned
    g_dmp.resetFIFO();
    ++g_fifo_overflows;
    return;
  }
  uint16_t packets = count / fw::kDmpPacketSize;
  for (uint16_t k = 0; k < packets; ++k) {
    uint8_t pkt[fw::kDmpPacketSize];
    g_dmp.getFIFOBytes(pkt, fw::kDmpPacketSize);
    float q[4];
    if (!fw::dmp_quaternion(pkt, q)) {  // misaligned packet: start over
      ++g_dmp_rejects;
      g_dmp.resetFIFO();
      return;
    }
    // older packets in a backlog were produced one DMP period apart before the newest
    int64_t t_k = ts - static_cast<int64_t>(packets - 1 - k) * kDmpPeriodUs;
    uint8_t buf[fw::kMaxDatagram];
    fw::Header h{FW_DEV, g_dmp_seq++, static_cast<uint64_t>(t_k), static_cast<uint64_t>(esp_timer_get_time())};
    send(buf, fw::encode_dmp(buf, sizeof buf, h, q));
  }
}

}  // namespace

void setup() {
  setup_link();
  Wire.begin(FW_I2C_SDA, FW_I2C_SCL, FW_I2C_HZ);
  if (!setup_raw()) {
    log_line("fusiond-fw: raw MPU-6050 at 0x68 not answering (check AD0 low, SDA/SCL, 3.3 V)");
    for (;;) delay(1000);
  }
  g_dmp_ok = setup_dmp();
  if (!g_dmp_ok) log_line("fusiond-fw: DMP MPU-6050 at 0x69 failed to start; sending imu only");
  pinMode(FW_RAW_INT_PIN, INPUT);
  attachInterrupt(digitalPinToInterrupt(FW_RAW_INT_PIN), on_raw_ready, RISING);
  if (g_dmp_ok) {
    pinMode(FW_DMP_INT_PIN, INPUT);
    attachInterrupt(digitalPinToInterrupt(FW_DMP_INT_PIN), on_dmp_ready, RISING);
  }
  log_line("fusiond-fw: running");
}

void loop() {
  service_raw();
  service_dmp();
#if FW_LINK != FW_LINK_SERIAL
  static uint32_t last = 0;
  if (millis() - last >= 5000) {  // health line on the USB console every 5 s
    last = millis();
    char line[160];
    snprintf(line, sizeof line, "fusiond-fw: imu %lu dmp %lu missed %lu i2c_err %lu fifo_oflow %lu dmp_rej %lu send_err %lu",
             (unsigned long)g_imu_seq, (unsigned long)g_dmp_seq, (unsigned long)g_raw_missed,
             (unsigned long)g_i2c_errors, (unsigned long)g_fifo_overflows, (unsigned long)g_dmp_rejects,
             (unsigned long)g_send_errors);
    log_line(line);
  }
#endif
}
