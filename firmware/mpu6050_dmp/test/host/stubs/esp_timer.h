// Host stand-in (ESP-IDF esp_timer): microseconds since boot, on the simulated clock.
#pragma once
#include <stdint.h>
int64_t esp_timer_get_time();
