// aero-rt reference bridge: serial <-> SPI for the Quanser AERO (first generation)
// QFLEX 2 Embedded panel. Framing: deploy/bridge.md (protocol version 1).
//
// UNTESTED ON HARDWARE. This sketch follows the public SPI layout and the aero-rt framing,
// but it has never run on a board or against a real AERO. Only its protocol logic has
// been exercised: tests/bridge_test.py compiles it for a PC against the Arduino stand-ins
// in deploy/firmware/host (a pty as Serial, a fake AERO on SPI) and drives it with the
// real qflex2-serial driver. Check it on the bench with the propellers clear and a hand on
// the power switch.
//
// Wiring (Arduino Uno / Nano): D13 SCK, D12 MISO, D11 MOSI, D10 chip select (active low),
// GND common with the QFLEX 2 Embedded panel. SPI mode 2, 1 MHz, MSB first.
// The PC side is the board's USB serial port at 1 000 000 baud, 8N1.
// A USB HID bridge (qflex2-hid://) needs a board with native USB and a raw-HID library;
// it carries the same messages, one per 64-byte report. It is not provided here.

#include <SPI.h>

static const uint8_t PIN_CS = 10;
static const uint32_t BAUD = 1000000UL;
static const uint8_t FRAME_LEN = 51;       // Base node 15 + Core node 36
static const uint8_t MAX_PAYLOAD = 57;
static const uint8_t PROTOCOL_VERSION = 1;
static const uint16_t WATCHDOG_MS = 100;

static const uint8_t T_TRANSFER = 0x01, T_HELLO = 0x02;
static const uint8_t T_TRANSFER_REPLY = 0x81, T_HELLO_REPLY = 0x82, T_ERROR = 0xFF;
static const uint8_t ERR_BAD_LENGTH = 1, ERR_UNKNOWN_TYPE = 2;
static const char NAME[] = "aero-rt bridge (Arduino, untested)";

static SPISettings spiSettings(1000000UL, MSBFIRST, SPI_MODE2);

// receive state
static uint8_t rx[5 + MAX_PAYLOAD + 2];
static uint8_t rxLen = 0;
static uint8_t rejected = 0;
static uint32_t lastTransferMs = 0;
static bool watchdogFired = false;

// CRC-16/CCITT-FALSE: poly 0x1021, init 0xFFFF, no reflection, no final XOR.
static uint16_t crc16(const uint8_t *data, uint8_t n) {
  uint16_t crc = 0xFFFF;
  for (uint8_t i = 0; i < n; i++) {
    crc ^= (uint16_t)data[i] << 8;
    for (uint8_t b = 0; b < 8; b++) {
      crc = (crc & 0x8000) ? (uint16_t)((crc << 1) ^ 0x1021) : (uint16_t)(crc << 1);
    }
  }
  return crc;
}

static void sendMessage(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t n) {
  uint8_t head[5] = {0xA5, 0x5A, type, seq, n};
  uint16_t crc = 0xFFFF;
  // CRC over type, seq, length, payload
  uint8_t body[3 + MAX_PAYLOAD];
  body[0] = type; body[1] = seq; body[2] = n;
  memcpy(body + 3, payload, n);
  crc = crc16(body, 3 + n);
  uint8_t tail[2] = {(uint8_t)(crc >> 8), (uint8_t)(crc & 0xFF)};
  Serial.write(head, 5);
  if (n) Serial.write(payload, n);
  Serial.write(tail, 2);
}

// One chip-select transaction; returns micros() at chip select fall.
static uint32_t spiFrame(const uint8_t *mosi, uint8_t *miso) {
  SPI.beginTransaction(spiSettings);
  uint32_t t = micros();
  digitalWrite(PIN_CS, LOW);
  for (uint8_t i = 0; i < FRAME_LEN; i++) {
    miso[i] = SPI.transfer(mosi[i]);
  }
  digitalWrite(PIN_CS, HIGH);
  SPI.endTransaction();
  return t;
}

// The bridge watchdog's frame: both motors 0 with the enable bit clear, LED blue.
static void safeFrame() {
  uint8_t mosi[FRAME_LEN];
  uint8_t miso[FRAME_LEN];
  memset(mosi, 0, sizeof(mosi));
  mosi[0] = 1;            // Base: mode
  mosi[2] = 0x07;         // write LED red, green, blue
  mosi[7] = 999 >> 8;     // blue = 999
  mosi[8] = 999 & 0xFF;
  mosi[15] = 1;           // Core: mode
  mosi[17] = 0x0F;        // write the motor commands: 0x0000 and 0x0000 (disabled)
  spiFrame(mosi, miso);
}

static void handle(uint8_t type, uint8_t seq, const uint8_t *payload, uint8_t n) {
  if (type == T_TRANSFER) {
    if (n != FRAME_LEN) {
      uint8_t code = ERR_BAD_LENGTH;
      sendMessage(T_ERROR, seq, &code, 1);
      return;
    }
    uint8_t out[1 + 4 + FRAME_LEN];
    uint32_t t = spiFrame(payload, out + 5);
    out[0] = rejected;
    out[1] = (uint8_t)(t >> 24); out[2] = (uint8_t)(t >> 16);
    out[3] = (uint8_t)(t >> 8);  out[4] = (uint8_t)t;
    lastTransferMs = millis();
    watchdogFired = false;
    sendMessage(T_TRANSFER_REPLY, seq, out, sizeof(out));
  } else if (type == T_HELLO) {
    if (n != 0) {
      uint8_t code = ERR_BAD_LENGTH;
      sendMessage(T_ERROR, seq, &code, 1);
      return;
    }
    uint8_t out[2 + sizeof(NAME) - 1];
    out[0] = PROTOCOL_VERSION;
    out[1] = FRAME_LEN;
    memcpy(out + 2, NAME, sizeof(NAME) - 1);
    sendMessage(T_HELLO_REPLY, seq, out, sizeof(out));
  } else {
    uint8_t code = ERR_UNKNOWN_TYPE;
    sendMessage(T_ERROR, seq, &code, 1);
  }
}

// Drop one byte and rescan for a start marker (resynchronisation after garbage).
static void dropOne() {
  uint8_t i = 1;
  while (i < rxLen && rx[i] != 0xA5) i++;
  memmove(rx, rx + i, rxLen - i);
  rxLen -= i;
}

static void receive(uint8_t byte) {
  if (rxLen == 0 && byte != 0xA5) return;
  if (rxLen == 1 && byte != 0x5A) {
    rxLen = 0;
    if (byte == 0xA5) rx[rxLen++] = byte;
    return;
  }
  rx[rxLen++] = byte;
  while (rxLen >= 5) {
    uint8_t n = rx[4];
    if (n > MAX_PAYLOAD) { rejected++; dropOne(); continue; }
    uint8_t total = 5 + n + 2;
    if (rxLen < total) return;
    uint16_t want = ((uint16_t)rx[total - 2] << 8) | rx[total - 1];
    if (crc16(rx + 2, 3 + n) != want) { rejected++; dropOne(); continue; }
    handle(rx[2], rx[3], rx + 5, n);
    memmove(rx, rx + total, rxLen - total);
    rxLen -= total;
  }
}

void setup() {
  pinMode(PIN_CS, OUTPUT);
  digitalWrite(PIN_CS, HIGH);
  SPI.begin();
  Serial.begin(BAUD);
  safeFrame();  // start with the amplifiers off
  lastTransferMs = millis();
}

void loop() {
  while (Serial.available() > 0) {
    receive((uint8_t)Serial.read());
  }
  uint32_t now = millis();
  if (now - lastTransferMs >= WATCHDOG_MS) {
    safeFrame();  // the PC went quiet: 0 V, amplifiers off, LED blue; again every 100 ms
    lastTransferMs = now;
    watchdogFired = true;
  }
}
