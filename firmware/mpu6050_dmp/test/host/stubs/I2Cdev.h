// Host stand-in: i2cdevlib's I2Cdev is not needed by the stub MPU6050 library below.
#pragma once
