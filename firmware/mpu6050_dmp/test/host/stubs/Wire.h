// Host stand-in for arduino-esp32 2.0.x TwoWire: the simulated I2C bus (../sim_board.cpp).
#pragma once
#include <stddef.h>
#include <stdint.h>

class TwoWire {
 public:
  bool begin(int sda, int scl, uint32_t frequency = 0);
  void beginTransmission(uint8_t address);
  size_t write(uint8_t data);
  uint8_t endTransmission(bool sendStop = true);
  uint8_t requestFrom(uint8_t address, uint8_t size);
  int read();
};
extern TwoWire Wire;
