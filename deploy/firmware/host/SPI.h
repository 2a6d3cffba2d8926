// Host build of the bridge sketch (tests only): SPI.h stand-in. See arduino_host.h.
#pragma once
#include "arduino_host.h"
