// Build-time configuration of the inertial controller.  Every value can be overridden with
// -D flags in platformio.ini (or PLATFORMIO_BUILD_FLAGS) without editing this file.
#pragma once

#define FW_LINK_WIFI 1
#define FW_LINK_ETH 2
#define FW_LINK_SERIAL 3

#ifndef FW_LINK
#define FW_LINK FW_LINK_WIFI  // how datagrams leave the board
#endif

// --- network (FW_LINK_WIFI / FW_LINK_ETH) ---------------------------------
#ifndef FW_WIFI_SSID
#define FW_WIFI_SSID ""
#endif
#ifndef FW_WIFI_PASS
#define FW_WIFI_PASS ""
#endif
#ifndef FW_TARGET_IP
#define FW_TARGET_IP "192.168.1.10"  // the fusiond host
#endif
#ifndef FW_TARGET_PORT
#define FW_TARGET_PORT 47800  // the daemon's ingest port
#endif
// LAN8720 PHY wiring of a WT32-ETH01 (ESP32 Arduino core 2.x ETH.begin arguments)
#ifndef FW_ETH_PHY_ADDR
#define FW_ETH_PHY_ADDR 1
#endif
#ifndef FW_ETH_POWER_PIN
#define FW_ETH_POWER_PIN 16
#endif
#ifndef FW_ETH_MDC_PIN
#define FW_ETH_MDC_PIN 23
#endif
#ifndef FW_ETH_MDIO_PIN
#define FW_ETH_MDIO_PIN 18
#endif

// --- serial link (FW_LINK_SERIAL): SLIP-framed datagrams ---------------------
#ifndef FW_SERIAL_BAUD
#define FW_SERIAL_BAUD 921600  // ~28 kB/s of datagrams needs > 300 kbaud
#endif

// --- boards: pins ------------------------------------------------------------
// esp32dev (any ESP32 DevKit): the ESP32's default I2C pins.
// WT32-ETH01 (FW_BOARD_WT32_ETH01): GPIO 21/22 are the LAN8720's TX_EN/TXD1 and are not on the headers;
// the RMII/MDIO/clock pins are 0, 16, 18, 19, 21, 22, 23, 25, 26, 27.  The free header pins without
// boot-strapping duties are 32, 33, 4, 14, 17 (and 35, 36, 39, input only); 2, 5, 12, 15 are strapping
// pins (12 pulled high at boot selects 1.8 V flash and the board does not boot).  I2C pull-ups hold
// SDA/SCL high at boot, so they go on 33/32; the interrupts (push-pull outputs of the MPU-6050s) on 35
// (input only) and 4.  See docs/CONTROLLERS.md for the sources.
#ifndef FW_DEV
#define FW_DEV 0  // stylus id on the wire
#endif
#if defined(FW_BOARD_WT32_ETH01)
#ifndef FW_I2C_SDA
#define FW_I2C_SDA 33
#endif
#ifndef FW_I2C_SCL
#define FW_I2C_SCL 32
#endif
#ifndef FW_RAW_INT_PIN
#define FW_RAW_INT_PIN 35
#endif
#ifndef FW_DMP_INT_PIN
#define FW_DMP_INT_PIN 4
#endif
#ifndef FW_STATUS_LED_PIN
#define FW_STATUS_LED_PIN 14  // no user LED on the board: LED + 1 kOhm to GND on GPIO 14
#endif
#else
#ifndef FW_I2C_SDA
#define FW_I2C_SDA 21
#endif
#ifndef FW_I2C_SCL
#define FW_I2C_SCL 22
#endif
#ifndef FW_RAW_INT_PIN
#define FW_RAW_INT_PIN 4  // INT of the raw MPU-6050 (AD0 low, 0x68)
#endif
#ifndef FW_DMP_INT_PIN
#define FW_DMP_INT_PIN 5  // INT of the DMP MPU-6050 (AD0 high, 0x69)
#endif
#ifndef FW_STATUS_LED_PIN
#define FW_STATUS_LED_PIN 2  // the on-board LED of most ESP32 DevKits; -1: no LED
#endif
#endif
#ifndef FW_I2C_HZ
#define FW_I2C_HZ 400000
#endif

#if defined(FW_BOARD_WT32_ETH01)
#define FW_PIN_IS_LAN8720_(p) \
  ((p) == 0 || (p) == 16 || (p) == 18 || (p) == 19 || (p) == 21 || (p) == 22 || (p) == 23 || (p) == 25 || \
   (p) == 26 || (p) == 27)
static_assert(!FW_PIN_IS_LAN8720_(FW_I2C_SDA) && !FW_PIN_IS_LAN8720_(FW_I2C_SCL), "WT32-ETH01: I2C pin used by the LAN8720");
static_assert(!FW_PIN_IS_LAN8720_(FW_RAW_INT_PIN) && !FW_PIN_IS_LAN8720_(FW_DMP_INT_PIN),
              "WT32-ETH01: interrupt pin used by the LAN8720");
static_assert(FW_I2C_SDA != 12 && FW_I2C_SCL != 12, "GPIO 12 pulled high at boot selects 1.8 V flash");
#endif

// --- never stall silently -------------------------------------------------------
#ifndef FW_LINK_TIMEOUT_MS
#define FW_LINK_TIMEOUT_MS 15000  // one Wi-Fi association / Ethernet link+DHCP attempt, then a message and a retry
#endif
#ifndef FW_HEALTH_MS
#define FW_HEALTH_MS 5000  // health line period (USB console, or log frames on the serial link)
#endif
#ifndef FW_DATA_READY_TIMEOUT_MS
#define FW_DATA_READY_TIMEOUT_MS 200  // no data-ready edge for this long: fault message, sensor set up again
#endif

#ifndef FW_RAW_RATE_HZ
#define FW_RAW_RATE_HZ 200  // 1 kHz / (1 + 4)
#endif
#ifndef FW_RAW_DLPF
#define FW_RAW_DLPF 3  // accel 44 Hz / 4.9 ms, gyro 42 Hz / 4.8 ms
#endif
#ifndef FW_ACCEL_RANGE
#define FW_ACCEL_RANGE fw::kAccel8g
#endif
#ifndef FW_GYRO_RANGE
#define FW_GYRO_RANGE fw::kGyro1000
#endif
#ifndef FW_GYRO_BIAS_SAMPLES
#define FW_GYRO_BIAS_SAMPLES 400  // 2 s at rest after boot; 0 disables
#endif
#ifndef FW_AXIS_MAP
#define FW_AXIS_MAP {1, 2, 3}  // sensor -> stylus body axes, +-1..3 (see fusion_wire.h remap_axes)
#endif
#ifndef FW_DMP_RATE_HZ
#define FW_DMP_RATE_HZ 100  // MotionApps 2.0 default FIFO rate
#endif
