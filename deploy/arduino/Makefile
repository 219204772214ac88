# Firmware for the Arduino Uno (ATmega328P, 16 MHz) and its host test harness.
#   make                 build/firmware.hex (avr-gcc)
#   make check-size      flash and static RAM against the Uno's limits (fails when over)
#   make host            build/host/protocol_harness (host cc) for tests/deploy/test_firmware_host.py
#   make vectors         regenerate test_vectors.json from protocol/firmware_logic.py
#   make flash PORT=/dev/ttyACM0   upload with avrdude through the Uno's bootloader
#   make sim             build/sim/: simavr driver + a hang-test firmware variant (libsimavr-dev)

MCU ?= atmega328p
F_CPU ?= 16000000UL
BUILD ?= build
AVR_CC ?= avr-gcc
AVR_OBJCOPY ?= avr-objcopy
AVR_SIZE ?= avr-size
HOST_CC ?= cc
PYTHON ?= ../../.venv/bin/python
PORT ?= /dev/ttyACM0
# 32 KiB flash minus the 512-byte Optiboot bootloader; 2 KiB SRAM.
FLASH_MAX ?= 32256
RAM_MAX ?= 2048

WARNINGS = -Wall -Wextra -Werror -Wshadow -Wstrict-prototypes
AVR_CFLAGS = -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 $(WARNINGS) -ffunction-sections -fdata-sections
AVR_LDFLAGS = -mmcu=$(MCU) -Wl,--gc-sections
HOST_CFLAGS = -O2 -std=c11 -pedantic $(WARNINGS)

LOGIC_SOURCES = protocol.c quadrature.c
HEADERS = protocol.h quadrature.h
FIRMWARE_SOURCES = main.c $(LOGIC_SOURCES)

.PHONY: all check-size host vectors flash clean sim

all: $(BUILD)/firmware.hex

$(BUILD) $(BUILD)/host:
	mkdir -p $@

$(BUILD)/firmware.elf: $(FIRMWARE_SOURCES) $(HEADERS) | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) $(AVR_LDFLAGS) -o $@ $(FIRMWARE_SOURCES)

$(BUILD)/firmware.hex: $(BUILD)/firmware.elf
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@

# Berkeley format: text data bss. Flash holds text + data (initial values); RAM holds data + bss
# (static only: the stack comes on top, a few dozen bytes here).
check-size: $(BUILD)/firmware.elf
	@$(AVR_SIZE) --format=berkeley $< | awk -v fmax=$(FLASH_MAX) -v rmax=$(RAM_MAX) \
	  'NR == 2 { flash = $$1 + $$2; ram = $$2 + $$3; \
	    printf "flash %d / %d bytes, static RAM %d / %d bytes\n", flash, fmax, ram, rmax; \
	    if (flash > fmax || ram > rmax) { print "firmware too large for an Arduino Uno"; exit 1 } }'

host: $(BUILD)/host/protocol_harness

$(BUILD)/host/protocol_harness: host/protocol_harness.c $(LOGIC_SOURCES) $(HEADERS) | $(BUILD)/host
	$(HOST_CC) $(HOST_CFLAGS) -o $@ host/protocol_harness.c $(LOGIC_SOURCES)

vectors:
	$(PYTHON) gen_test_vectors.py

flash: $(BUILD)/firmware.hex
	avrdude -p m328p -c arduino -P $(PORT) -b 115200 -U flash:w:$<:i

clean:
	rm -rf $(BUILD)

# simavr runs of the real firmware image (tests/deploy/test_firmware_host.py): the driver program, and a
# variant whose main loop hangs after HANG_AFTER_LOOPS loops, to exercise the watchdog.
HANG_AFTER_LOOPS ?= 10
SIM_CFLAGS = -O2 -std=gnu11 -Wall -Wextra -Werror $(shell pkg-config --cflags simavr 2>/dev/null || echo -I/usr/include/simavr)
SIM_LIBS = -lsimavr -lelf

sim: $(BUILD)/firmware.elf $(BUILD)/sim/firmware_sim $(BUILD)/sim/firmware_hang.elf

$(BUILD)/sim:
	mkdir -p $@

$(BUILD)/sim/firmware_sim: sim/firmware_sim.c | $(BUILD)/sim
	$(HOST_CC) $(SIM_CFLAGS) -o $@ $< $(SIM_LIBS)

$(BUILD)/sim/firmware_hang.elf: $(FIRMWARE_SOURCES) $(HEADERS) | $(BUILD)/sim
	$(AVR_CC) $(AVR_CFLAGS) -DFIRMWARE_TEST_HANG_AFTER_LOOPS=$(HANG_AFTER_LOOPS) $(AVR_LDFLAGS) -o $@ $(FIRMWARE_SOURCES)
