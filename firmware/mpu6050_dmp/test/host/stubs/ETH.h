// Host stand-in for arduino-esp32 2.0.x ETH (the 2.0.x begin() argument order), simulated PHY.
#pragma once
#include "Arduino.h"

typedef enum { ETH_PHY_LAN8720, ETH_PHY_TLK110, ETH_PHY_RTL8201, ETH_PHY_DP83848, ETH_PHY_DM9051, ETH_PHY_KSZ8081 } eth_phy_type_t;
typedef enum { ETH_CLOCK_GPIO0_IN, ETH_CLOCK_GPIO0_OUT, ETH_CLOCK_GPIO16_OUT, ETH_CLOCK_GPIO17_OUT } eth_clock_mode_t;

class ETHClass {
 public:
  bool begin(uint8_t phy_addr, int power, int mdc, int mdio, eth_phy_type_t type, eth_clock_mode_t clk_mode,
             bool use_mac_from_efuse = false);
  bool linkUp();
  IPAddress localIP();
};
extern ETHClass ETH;
