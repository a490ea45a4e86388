// Host stand-in for arduino-esp32 2.0.x WiFiUDP: datagrams are captured by the simulated board.
#pragma once
#include "Arduino.h"

class WiFiUDP {
 public:
  uint8_t begin(uint16_t port);
  int beginPacket(IPAddress ip, uint16_t port);
  size_t write(const uint8_t* buffer, size_t size);
  int endPacket();

 private:
  uint8_t buf_[1500];
  size_t len_ = 0;
  IPAddress ip_;
  uint16_t port_ = 0;
};
