# Builds libehopt_mpc.so (the controller) and example (a closed loop on the model).
# C99, libm only. `make CC=clang`, `make EXTRA_CFLAGS=-DEHOPT_MPC_TIMING` (phase timers,
# POSIX clock_gettime) as needed.
CC = gcc
CFLAGS = -std=c99 -O2 -Wall -fPIC
EXTRA_CFLAGS =
LDLIBS = -lm
OBJ = ehopt_mpc.o ehopt_mpc_gen.o ehopt_qp.o
HDR = ehopt_mpc.h ehopt_mpc_config.h ehopt_mpc_gen.h ehopt_qp.h ehopt_qp_config.h

all: libehopt_mpc.so example

%.o: %.c $(HDR)
	$(CC) $(CFLAGS) $(EXTRA_CFLAGS) -c -o $@ $<

libehopt_mpc.so: $(OBJ)
	$(CC) -shared -o $@ $(OBJ) $(LDLIBS)

example: example.o $(OBJ)
	$(CC) -o $@ example.o $(OBJ) $(LDLIBS)

clean:
	rm -f $(OBJ) example.o libehopt_mpc.so example

.PHONY: all clean
