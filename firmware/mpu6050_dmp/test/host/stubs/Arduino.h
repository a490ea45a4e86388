// Host stand-in for the arduino-esp32 2.0.x core: only the API src/main.cpp uses, with the same
// signatures, so that main.cpp compiles unchanged with -Wall -Wextra -Werror.  The bodies are the
// simulated board in ../sim_board.cpp (simulated time, a fake I2C bus, captured output).
// Written for tests/firmware/test_main_host.py; not a copy of the core.
#pragma once

#include <stddef.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define IRAM_ATTR
#define HIGH 0x1
#define LOW 0x0
#define INPUT 0x01
#define OUTPUT 0x03
#define RISING 0x01
#define digitalPinToInterrupt(p) (p)

void pinMode(uint8_t pin, uint8_t mode);
void digitalWrite(uint8_t pin, uint8_t val);
void attachInterrupt(uint8_t pin, void (*isr)(void), int mode);
void noInterrupts();
void interrupts();
unsigned long millis();
unsigned long micros();
void delay(uint32_t ms);

class IPAddress {
 public:
  IPAddress() : b_{0, 0, 0, 0} {}
  IPAddress(uint8_t a, uint8_t b, uint8_t c, uint8_t d) : b_{a, b, c, d} {}
  bool fromString(const char* s);
  uint8_t operator[](int i) const { return b_[i & 3]; }
  bool operator==(const IPAddress& o) const { return memcmp(b_, o.b_, 4) == 0; }

 private:
  uint8_t b_[4];
};

class HardwareSerial {
 public:
  void begin(unsigned long baud);
  size_t write(const uint8_t* buf, size_t n);
  size_t println(const char* s);
};
extern HardwareSerial Serial;
