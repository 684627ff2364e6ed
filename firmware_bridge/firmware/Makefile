# The MCU side of the tdfh wire protocol.
#
#   make test        host build with gcc (-Wall -Wextra -Werror), run the vector and scenario tests
#   make asan        the same under AddressSanitizer and UBSan
#   make board-check the board layers and main.c compiled for syntax and warnings on the host
#   make sitl        the firmware in the loop: main.c on the host board (board/sitl/), the binary
#                    $(BUILD)/tdfh-sitl that `python -m hil serial --mcu sitl` runs (docs/hil.md)
#   make libmcu      the MCU core as a host shared library, $(BUILD)/libtdfh_mcu.so (tdfh_mcu.c,
#                    tdfh_proto.c and host/tdfh_layout.c), that the in-process emulator drives through
#                    ctypes (hil/mcu_core.py: `python -m hil can`, `python -m hil serial --mcu core`)
#   make firmware    the Nucleo-F446RE image with arm-none-eabi-gcc (FW_DEFS=-DTDFH_USE_CAN=1: the CAN
#                    link; see firmware_bridge/PROTOCOL.md)
#
# BUILD is where objects go (default ./build); tests pass a temporary folder.

ifeq ($(origin CC),default)
CC := gcc
endif
BUILD ?= build
WARN := -Wall -Wextra -Werror -pedantic -Wshadow -Wconversion -Wstrict-prototypes -Wmissing-prototypes
CFLAGS ?= -std=c99 -O2 -g
HERE := $(dir $(lastword $(MAKEFILE_LIST)))
DATA := $(HERE)..
CORE := $(HERE)tdfh_proto.c $(HERE)tdfh_mcu.c
HDRS := $(HERE)tdfh_proto.h $(HERE)tdfh_mcu.h $(HERE)tests/testutil.h

.PHONY: test asan board-check sitl libmcu firmware clean

$(BUILD)/test_vectors: $(HERE)tests/test_vectors.c $(CORE) $(HDRS)
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) $(WARN) -Wno-missing-prototypes -o $@ $(HERE)tests/test_vectors.c $(CORE)

$(BUILD)/test_mcu: $(HERE)tests/test_mcu.c $(CORE) $(HDRS)
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) $(WARN) -Wno-missing-prototypes -o $@ $(HERE)tests/test_mcu.c $(CORE)

$(BUILD)/decode_stream: $(HERE)tests/decode_stream.c $(CORE) $(HDRS)
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) $(WARN) -Wno-missing-prototypes -o $@ $(HERE)tests/decode_stream.c $(CORE)

test: $(BUILD)/test_vectors $(BUILD)/test_mcu $(BUILD)/decode_stream
	$(BUILD)/test_vectors $(DATA)/vectors.txt
	$(BUILD)/test_mcu $(DATA)/mcu_scenarios.txt

asan:
	$(MAKE) -f $(HERE)Makefile BUILD=$(BUILD)/asan CFLAGS="-std=c99 -O1 -g -fsanitize=address,undefined -fno-sanitize-recover=all -fno-omit-frame-pointer" test

board-check:
	$(CC) -std=c99 $(WARN) -fsyntax-only -I$(HERE) $(HERE)board/nucleo_f446re/board.c
	$(CC) -std=c99 $(WARN) -fsyntax-only -I$(HERE) $(HERE)main.c
	$(CC) -std=c99 $(WARN) -fsyntax-only -I$(HERE) $(HERE)board/nucleo_f446re/startup.c
	$(CC) -std=c99 $(WARN) -fsyntax-only -I$(HERE) $(HERE)board/sitl/board.c

SITL_SRC := $(HERE)main.c $(HERE)board/sitl/board.c $(CORE)

$(BUILD)/tdfh-sitl: $(SITL_SRC) $(HERE)board/board.h $(HERE)tdfh_proto.h $(HERE)tdfh_mcu.h
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) $(WARN) -I$(HERE) -o $@ $(SITL_SRC)

sitl: $(BUILD)/tdfh-sitl

LIB_SRC := $(CORE) $(HERE)host/tdfh_layout.c

$(BUILD)/libtdfh_mcu.so: $(LIB_SRC) $(HERE)tdfh_proto.h $(HERE)tdfh_mcu.h
	@mkdir -p $(BUILD)
	$(CC) $(CFLAGS) $(WARN) -fPIC -shared -I$(HERE) -o $@ $(LIB_SRC)

libmcu: $(BUILD)/libtdfh_mcu.so

ARM_CC ?= arm-none-eabi-gcc
ARM_FLAGS := -mcpu=cortex-m4 -mthumb -mfloat-abi=hard -mfpu=fpv4-sp-d16 -std=c99 -O2 -g \
	-ffreestanding -ffunction-sections -fdata-sections -nostdlib $(WARN)

firmware:
	@mkdir -p $(BUILD)/arm
	$(ARM_CC) $(ARM_FLAGS) $(FW_DEFS) -I$(HERE) -T$(HERE)board/nucleo_f446re/f446re.ld -Wl,--gc-sections \
		-o $(BUILD)/arm/tdfh-f446re.elf $(HERE)board/nucleo_f446re/startup.c \
		$(HERE)board/nucleo_f446re/board.c $(HERE)main.c $(CORE) -lgcc
	arm-none-eabi-objcopy -O binary $(BUILD)/arm/tdfh-f446re.elf $(BUILD)/arm/tdfh-f446re.bin
	arm-none-eabi-size $(BUILD)/arm/tdfh-f446re.elf

clean:
	rm -rf $(BUILD)
