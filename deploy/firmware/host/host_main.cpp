// Host build of the bridge sketch, for tests only (see arduino_host.h).
// Usage: aero_bridge_host LOGFILE. Prints the pty path on stdout, logs every SPI frame
// (MOSI, hex) as one line to LOGFILE, runs setup() then loop() until killed.
#include "arduino_host.h"
#include <fcntl.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

void setup();
void loop();

HostSerial Serial;
HostSPI SPI;
static int master = -1;
static FILE *logf = nullptr;
static uint8_t mosi[64], miso[64];
static int pos = 0;
static bool selected = false;
static int32_t enc[4] = {0, 0, 0, 0};
static uint8_t spiMode = 0;
static uint32_t spiClock = 0;

static uint64_t nowUs() {
  timespec ts;
  clock_gettime(CLOCK_MONOTONIC, &ts);
  return (uint64_t)ts.tv_sec * 1000000ULL + ts.tv_nsec / 1000;
}
static uint64_t t0 = nowUs();
uint32_t micros() { return (uint32_t)(nowUs() - t0); }
uint32_t millis() { return (uint32_t)((nowUs() - t0) / 1000); }
void pinMode(uint8_t, uint8_t) {}

static void put24(uint8_t *p, int32_t v) {
  uint32_t u = (uint32_t)v & 0xFFFFFF;
  p[0] = u >> 16; p[1] = u >> 8; p[2] = u;
}
static int32_t get24(const uint8_t *p) {
  int32_t v = ((int32_t)p[0] << 16) | (p[1] << 8) | p[2];
  return (v & 0x800000) ? v - 0x1000000 : v;
}

void digitalWrite(uint8_t pin, uint8_t value) {
  if (pin != 10) return;
  if (value == LOW && !selected) {  // chip select falls: the AERO latches its outputs
    selected = true;
    pos = 0;
    memset(miso, 0, sizeof(miso));
    miso[0] = 772 >> 8; miso[1] = 772 & 0xFF;
    put24(miso + 2, enc[2]);
    put24(miso + 5, enc[3]);
    miso[15] = 775 >> 8; miso[16] = 775 & 0xFF;
  } else if (value == HIGH && selected) {  // chip select rises: apply presets, count, log
    selected = false;
    if (mosi[2] & 0x08) enc[2] = get24(mosi + 9);
    if (mosi[2] & 0x10) enc[3] = get24(mosi + 12);
    enc[2] += 1;
    enc[3] += 2;
    fprintf(logf, "%d %u ", spiMode, spiClock);
    for (int i = 0; i < pos; i++) fprintf(logf, "%02x", mosi[i]);
    fprintf(logf, "\n");
    fflush(logf);
  }
}

void HostSPI::begin() {}
void HostSPI::beginTransaction(const SPISettings &s) { spiMode = s.mode; spiClock = s.clock; }
void HostSPI::endTransaction() {}
uint8_t HostSPI::transfer(uint8_t b) {
  uint8_t r = pos < 64 ? miso[pos] : 0;
  if (pos < 64) mosi[pos] = b;
  pos++;
  return r;
}

static uint8_t inbuf[4096];
static int inLen = 0, inPos = 0;
void HostSerial::begin(uint32_t) {}
int HostSerial::available() {
  if (inPos < inLen) return inLen - inPos;
  pollfd p = {master, POLLIN, 0};
  if (poll(&p, 1, 1) > 0) {
    ssize_t n = ::read(master, inbuf, sizeof(inbuf));
    if (n > 0) { inLen = (int)n; inPos = 0; return inLen; }
  }
  return 0;
}
int HostSerial::read() { return inPos < inLen ? inbuf[inPos++] : -1; }
size_t HostSerial::write(const uint8_t *buf, size_t n) {
  return (size_t)::write(master, buf, n);
}

int main(int argc, char **argv) {
  if (argc != 2) { fprintf(stderr, "usage: %s LOGFILE\n", argv[0]); return 2; }
  logf = fopen(argv[1], "w");
  master = posix_openpt(O_RDWR | O_NOCTTY);
  if (master < 0 || grantpt(master) || unlockpt(master)) { perror("pty"); return 1; }
  const char *path = ptsname(master);
  int slave = open(path, O_RDWR | O_NOCTTY);  // held open so the pty survives reconnects
  termios t;
  tcgetattr(slave, &t);
  cfmakeraw(&t);
  tcsetattr(slave, TCSANOW, &t);
  printf("%s\n", path);
  fflush(stdout);
  setup();
  for (;;) loop();
}
