# hil/Makefile -- firmware (ATmega2560, Debian avr-gcc + Arduino core), simavr emulator and the
# native parser test. Outputs go to hil/build/ (gitignored).
#   make -C hil firmware    -> build/firmware/ankle_rig.elf/.hex (prints avr-size)
#   make -C hil emulator    -> firmware + build/emulator/ankle_emu
#   make -C hil test-parser -> build/test/test_parser (native gcc, hilproto.c; needs no AVR package)
#   make -C hil flash PORT=/dev/ttyACM0 -> firmware, then avrdude onto a Mega2560 (under timeout)
# When run as root and the Debian packages are missing, they are installed with apt-get.
#
# The build rules list the Arduino core's sources with $(wildcard ...), which make evaluates when it
# reads this file. On a fresh machine the core appears only when `deps` installs it, so each public
# target first runs `deps` and then re-reads this file in a sub-make (STAGE=build) that sees the
# installed files.

HERE := $(patsubst %/,%,$(dir $(abspath $(lastword $(MAKEFILE_LIST)))))
BUILD ?= $(HERE)/build
ARDUINO_DIR ?= /usr/share/arduino
CORE_DIR := $(ARDUINO_DIR)/hardware/arduino/avr/cores/arduino
VARIANT_DIR := $(ARDUINO_DIR)/hardware/arduino/avr/variants/mega
SKETCH_DIR := $(HERE)/firmware/ankle_rig
PACKAGES := gcc-avr avr-libc arduino-core-avr simavr libsimavr-dev libelf-dev arduino-builder

AVR_CC := avr-gcc
AVR_CXX := avr-g++
AVR_SIZE := avr-size
AVR_OBJCOPY := avr-objcopy
CC ?= cc

MCU_FLAGS := -mmcu=atmega2560 -DF_CPU=16000000L -DARDUINO=10819 -DARDUINO_AVR_MEGA2560 -DARDUINO_ARCH_AVR
COMMON := $(MCU_FLAGS) -Os -flto -ffunction-sections -fdata-sections -Wall \
          -I$(CORE_DIR) -I$(VARIANT_DIR) -I$(SKETCH_DIR)
AVR_CFLAGS := $(COMMON) -std=gnu11
AVR_CXXFLAGS := $(COMMON) -std=gnu++11 -fpermissive -fno-exceptions -fno-threadsafe-statics \
                -DDECIMAL_DIG=__DECIMAL_DIG__
AVR_LDFLAGS := $(MCU_FLAGS) -Os -flto -fuse-linker-plugin -Wl,--gc-sections

FW_BUILD := $(BUILD)/firmware
CORE_C := $(wildcard $(CORE_DIR)/*.c)
CORE_CPP := $(wildcard $(CORE_DIR)/*.cpp)
CORE_S := $(wildcard $(CORE_DIR)/*.S)
CORE_OBJ := $(patsubst $(CORE_DIR)/%,$(FW_BUILD)/core/%.o,$(CORE_C) $(CORE_CPP) $(CORE_S))
SKETCH_SRC := $(SKETCH_DIR)/ankle_rig.ino $(SKETCH_DIR)/hilproto.c $(SKETCH_DIR)/uart0.c
SKETCH_HDR := $(wildcard $(SKETCH_DIR)/*.h)
ELF := $(FW_BUILD)/ankle_rig.elf

EMU_BUILD := $(BUILD)/emulator
EMU := $(EMU_BUILD)/ankle_emu
EMU_SRC := $(wildcard $(HERE)/emulator/*.c)
EMU_HDR := $(wildcard $(HERE)/emulator/*.h)
EMU_CFLAGS := -O2 -g -Wall -std=gnu11 -I/usr/include/simavr
EMU_LIBS := -lsimavr -lsimavrparts -lutil -lpthread -lm -lelf

TEST_BIN := $(BUILD)/test/test_parser

# flash: avrdude through the Mega2560's stk500v2 bootloader ("wiring"), as the Arduino IDE does.
HEX := $(FW_BUILD)/ankle_rig.hex
AVRDUDE ?= avrdude
FLASH_TIMEOUT ?= 60
AVRDUDE_FLAGS := -p atmega2560 -c wiring -P '$(PORT)' -b 115200 -D -U flash:w:$(HEX):i
# One line when PORT is unset or absent: the ports that exist and how to pass one. Run before deps
# and the build (a wrong port fails at once) and again just before avrdude (board unplugged meanwhile).
FLASH_CHECK_PORT = port='$(PORT)'; \
	if [ -z "$$port" ] || [ ! -e "$$port" ]; then \
	  found=""; for p in /dev/ttyACM* /dev/ttyUSB*; do [ -e "$$p" ] && found="$$found $$p"; done; \
	  [ -n "$$found" ] || found=" none found"; \
	  if [ -z "$$port" ]; then what="no PORT given"; else what="serial port $$port does not exist"; fi; \
	  echo "flash: $$what; serial ports here:$$found; pass one as: make -C hil flash PORT=/dev/ttyACM0" >&2; \
	  exit 1; \
	fi

.PHONY: all firmware emulator test-parser deps clean flash arduino-build

# arduino-build: the sketch built as the Arduino IDE builds it, by Debian's arduino-builder (its own
# core build; the sketch's 128-byte serial rings are in uart0.c, so they do not depend on it).
# DECIMAL_DIG: Debian 12's core (WString.cpp) uses it without defining it; the IDE needs the same flag.
ARDUINO_BUILDER ?= arduino-builder
AB_BUILD := $(BUILD)/arduino-builder
AB_ELF := $(AB_BUILD)/ankle_rig.ino.elf
AB_FLAGS := -compile -quiet -hardware /usr/share/arduino-builder -hardware $(ARDUINO_DIR)/hardware \
            -tools /usr/share/arduino-builder -fqbn arduino:avr:mega:cpu=atmega2560 -build-path $(AB_BUILD) \
            -prefs=compiler.cpp.extra_flags=-DDECIMAL_DIG=__DECIMAL_DIG__

ifneq ($(STAGE),build)

all firmware emulator arduino-build: deps
	@$(MAKE) --no-print-directory -f $(HERE)/Makefile STAGE=build $@

# flash checks PORT before anything else, then runs deps and the build stage like the targets above.
flash:
	@$(FLASH_CHECK_PORT)
	@$(MAKE) --no-print-directory -f $(HERE)/Makefile deps
	@$(MAKE) --no-print-directory -f $(HERE)/Makefile STAGE=build $@

else

all: emulator test-parser
firmware: $(ELF)
emulator: firmware $(EMU)
arduino-build: $(AB_ELF)

$(AB_ELF): $(SKETCH_SRC) $(SKETCH_HDR)
	@mkdir -p $(AB_BUILD)
	$(ARDUINO_BUILDER) $(AB_FLAGS) $(SKETCH_DIR)/ankle_rig.ino

# avrdude is not in PACKAGES (deps is unchanged): installed here when root, else named.
# timeout: a missing or wrong board must not hang make (exit 124 = TERM, 137 = KILL 5 s later).
flash: firmware $(HEX)
	@$(FLASH_CHECK_PORT)
	@if ! command -v $(AVRDUDE) >/dev/null 2>&1; then \
	  if [ "$$(id -u)" = 0 ]; then echo "installing: avrdude"; \
	    apt-get update -qq || true; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq avrdude || exit 1; \
	  else echo "flash: avrdude is not installed (run as root or: sudo apt-get install avrdude)" >&2; exit 1; fi; \
	fi
	@echo "flashing $(HEX) to $(PORT) (timeout $(FLASH_TIMEOUT) s)"
	@timeout -k 5 $(FLASH_TIMEOUT) $(AVRDUDE) $(AVRDUDE_FLAGS); rc=$$?; \
	if [ $$rc = 124 ] || [ $$rc = 137 ]; then \
	  echo "flash: avrdude timed out after $(FLASH_TIMEOUT) s on $(PORT): wrong port, board not in its bootloader (press RESET, check the cable), or another process holding the port (ankle-ocp run/acquire, a serial monitor; see: fuser $(PORT))" >&2; exit 1; \
	elif [ $$rc != 0 ]; then \
	  echo "flash: avrdude failed (exit $$rc) on $(PORT): is it a Mega2560 with its stock bootloader, and no other process on the port?" >&2; exit $$rc; \
	fi

$(HEX): $(ELF)
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@

endif

test-parser: $(TEST_BIN)

deps:
	@missing=""; for p in $(PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then echo "installing:$$missing"; \
	    apt-get update -qq || true; DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $$missing; \
	  else echo "missing Debian packages:$$missing (run as root or: sudo apt-get install$$missing)" >&2; exit 1; fi; \
	fi

$(FW_BUILD)/core/%.c.o: $(CORE_DIR)/%.c
	@mkdir -p $(dir $@)
	$(AVR_CC) $(AVR_CFLAGS) -c $< -o $@
$(FW_BUILD)/core/%.cpp.o: $(CORE_DIR)/%.cpp
	@mkdir -p $(dir $@)
	$(AVR_CXX) $(AVR_CXXFLAGS) -c $< -o $@
$(FW_BUILD)/core/%.S.o: $(CORE_DIR)/%.S
	@mkdir -p $(dir $@)
	$(AVR_CC) $(MCU_FLAGS) -x assembler-with-cpp -flto -I$(CORE_DIR) -I$(VARIANT_DIR) -c $< -o $@

$(FW_BUILD)/core.a: $(CORE_OBJ)
	@test -n "$(CORE_OBJ)" || { echo "no Arduino core sources in $(CORE_DIR) (is arduino-core-avr installed?)" >&2; exit 1; }
	rm -f $@
	avr-gcc-ar rcs $@ $^

$(FW_BUILD)/ankle_rig.ino.o: $(SKETCH_DIR)/ankle_rig.ino $(SKETCH_HDR)
	@mkdir -p $(dir $@)
	$(AVR_CXX) $(AVR_CXXFLAGS) -x c++ -c $< -o $@
$(FW_BUILD)/%.c.o: $(SKETCH_DIR)/%.c $(SKETCH_HDR)
	@mkdir -p $(dir $@)
	$(AVR_CC) $(AVR_CFLAGS) -c $< -o $@

SKETCH_OBJ := $(FW_BUILD)/ankle_rig.ino.o $(FW_BUILD)/hilproto.c.o $(FW_BUILD)/uart0.c.o
$(ELF): $(SKETCH_OBJ) $(FW_BUILD)/core.a
	$(AVR_CXX) $(AVR_LDFLAGS) -o $@ $(SKETCH_OBJ) $(FW_BUILD)/core.a -lm
	$(AVR_OBJCOPY) -O ihex -R .eeprom $@ $(FW_BUILD)/ankle_rig.hex
	@echo "firmware size (ATmega2560: 262144 B flash, 8192 B RAM; data+bss = static RAM):"
	@$(AVR_SIZE) -A $@ | awk '/^\.text|^\.data|^\.bss/ {print "  " $$1 " " $$2 " B"}'
	@$(AVR_SIZE) $@

$(EMU): $(EMU_SRC) $(EMU_HDR)
	@mkdir -p $(dir $@)
	$(CC) $(EMU_CFLAGS) -o $@ $(EMU_SRC) $(EMU_LIBS)

$(TEST_BIN): $(HERE)/firmware/test/test_parser.c $(SKETCH_DIR)/hilproto.c $(SKETCH_DIR)/hilproto.h $(SKETCH_DIR)/config.h
	@mkdir -p $(dir $@)
	$(CC) -O1 -g -Wall -Wextra -std=c99 -fsanitize=address,undefined -fno-omit-frame-pointer \
	  -I$(SKETCH_DIR) -o $@ $(HERE)/firmware/test/test_parser.c $(SKETCH_DIR)/hilproto.c

clean:
	rm -rf $(BUILD)
