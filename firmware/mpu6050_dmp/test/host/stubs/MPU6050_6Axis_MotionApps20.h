// Host stand-in for the MPU6050 library (electroniccats/MPU6050, MotionApps 2.0) at its API level:
// the methods src/main.cpp calls, with the library's signatures.  The DMP chip behind it is simulated
// in ../sim_board.cpp (42-byte MotionApps 2.0 FIFO packets at 100 Hz of a known orientation); the
// library's register-level logic (DMP image upload, FIFO register reads) is not exercised here.
#pragma once
#include <stdint.h>

class MPU6050_6Axis_MotionApps20 {
 public:
  MPU6050_6Axis_MotionApps20(uint8_t address = 0x68, void* wireObj = 0) : address_(address) { (void)wireObj; }
  void initialize();
  bool testConnection();
  uint8_t dmpInitialize();
  void setDMPEnabled(bool enabled);
  uint8_t getIntStatus();
  uint16_t getFIFOCount();
  void resetFIFO();
  void getFIFOBytes(uint8_t* data, uint8_t length);
  uint16_t dmpGetFIFOPacketSize();

 private:
  uint8_t address_;
};
typedef MPU6050_6Axis_MotionApps20 MPU6050;
