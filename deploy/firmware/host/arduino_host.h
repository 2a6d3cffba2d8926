// Host build of the bridge sketch, for tests only: the few Arduino calls the sketch uses,
// on a Linux PC. Serial is a pseudo-terminal; SPI is a fake AERO (module IDs 772/775,
// encoders that honour presets and count). This checks the sketch's framing, CRC,
// resynchronisation and watchdog logic against the real host driver; it says nothing
// about the sketch on a real board (SPI timing, AVR, USB serial).
#pragma once
#include <stdint.h>
#include <string.h>
#include <stddef.h>

#define OUTPUT 1
#define INPUT 0
#define HIGH 1
#define LOW 0
#define MSBFIRST 1
#define SPI_MODE2 2

void pinMode(uint8_t pin, uint8_t mode);
void digitalWrite(uint8_t pin, uint8_t value);
uint32_t micros();
uint32_t millis();

struct HostSerial {
  void begin(uint32_t baud);
  int available();
  int read();
  size_t write(const uint8_t *buf, size_t n);
};
extern HostSerial Serial;

struct SPISettings {
  SPISettings(uint32_t clock, uint8_t order, uint8_t mode) : clock(clock), order(order), mode(mode) {}
  uint32_t clock;
  uint8_t order, mode;
};

struct HostSPI {
  void begin();
  void beginTransaction(const SPISettings &s);
  uint8_t transfer(uint8_t b);
  void endTransaction();
};
extern HostSPI SPI;
