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

// --- sensors -----------------------------------------------------------------
#ifndef FW_DEV
#define FW_DEV 0  // stylus id on the wire
#endif
#ifndef FW_I2C_SDA
#define FW_I2C_SDA 21
#endif
#ifndef FW_I2C_SCL
#define FW_I2C_SCL 22
#endif
#ifndef FW_I2C_HZ
#define FW_I2C_HZ 400000
#endif
#ifndef FW_RAW_INT_PIN
#define FW_RAW_INT_PIN 4  // INT of the raw MPU-6050 (AD0 low, 0x68)
#endif
#ifndef FW_DMP_INT_PIN
#define FW_DMP_INT_PIN 5  // INT of the DMP MPU-6050 (AD0 high, 0x69)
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
