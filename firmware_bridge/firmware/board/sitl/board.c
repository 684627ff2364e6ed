/*
 * Host board (SITL): the firmware's main loop (main.c) and MCU core run as a Linux process, with the
 * simulated world of the HIL emulator (hil/sitl.py) around it. Not real-time side: this is the board.
 *
 *   tick      CLOCK_MONOTONIC, absolute deadlines (clock_nanosleep TIMER_ABSTIME, next += 1 ms);
 *             TDFH_SITL_DRIFT_PPB (signed, at most 1e7 either way) makes the board's crystal run
 *             at (1 + ppb 1e-9) of the host clock: each tick is 1 ms / (1 + ppb 1e-9) of host time,
 *             exactly (a remainder is carried from tick to tick), and micros still counts 1000 per
 *             tick, as a timer clocked by that crystal does;
 *             a host up to 100 ms late runs the missed ticks 0.25 ms apart; beyond that they are
 *             skipped and counted (the MCU's clock pauses with its host, as the in-process MCU's does)
 *   lockstep  the firmware never runs far ahead of its world: before tick k it waits for the world's
 *             answer to tick k-5 at least, at most 100 ms (then the tick runs on the last counts);
 *             the inputs of a tick are the newest the world has sent
 *   micros    the scheduled time of the current tick (a SysTick that fires on time), from
 *             TDFH_SITL_T0_US (default 0), wrapping at 2^32
 *   serial    TDFH_SITL_SERIAL=PATH: a tty (a pty's slave) opened raw and non-blocking; unset: the
 *             board makes its own pty and prints "sitl: serial pty PATH" on stderr (the daemon
 *             opens PATH directly, a still world)
 *   world     TDFH_SITL_WORLD=FD: an inherited AF_UNIX SOCK_SEQPACKET socket (see below); unset:
 *             a still world (counts 0, e-stop closed, no encoder fault)
 *   config    TDFH_SITL_WD_MS, TDFH_SITL_ENC_STUCK_MS, TDFH_SITL_CPR, TDFH_SITL_SEQ0 override main.c's
 *             defaults (TDFH_SITL_T0_US and TDFH_SITL_DRIFT_PPB: the clock, above)
 *   CAN       none (board_can_* receive and send nothing); watchdog: none (the host has its own)
 *
 * The world link, one datagram per message, little-endian:
 *   world -> firmware, 12 bytes: int32 pitch, int32 yaw counts, uint8 e-stop open, uint8 encoder
 *     fault line, uint8 kind, uint8 0. The board keeps the newest one; the inputs of tick k are the
 *     newest datagram when tick k runs. Kind 0 is the answer to a tick (the lockstep counts those);
 *     kind 1 is an input change between two answers (a pin that changes mid-period: an e-stop
 *     opening reaches the next tick, as the real board's input does, not the one after).
 *   firmware -> world, 24 bytes: uint32 tick number (from 0 at boot), uint16 main-rotor, tail-rotor
 *     and servo widths in us, uint16 ticks skipped so far (saturating), uint64 CLOCK_MONOTONIC ns
 *     when the widths were set (what the outputs did when, whatever the world's own delays), uint32
 *     serial bytes received so far (wrapping; the world learns in which tick a command arrived):
 *     sent by board_set_pulses, once per tick. The world answers every one with exactly one kind-0
 *     datagram, and sends one first.
 * The board exits (status 0) when the world's end of the link closes, and waits at most 5 s for
 * the world's first datagram at start.
 */
#define _GNU_SOURCE
#include "../board.h"

#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/socket.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#define PERIOD_NS 1000000L
#define CATCH_UP_NS 100000000L
#define CATCH_UP_GAP_NS 250000L
#define WORLD_WAIT_MS 100
#define WORLD_AHEAD 4u
#define WORLD_IN_LEN 12
#define WORLD_OUT_LEN 24
#define DRIFT_PPB_MAX 10000000L
#define PPB 1000000000LL

static int serial_fd = -1, world_fd = -1;
static struct timespec deadline, last_tick;
static int tick_due;
static uint32_t tick_count, t0_us, world_count, skipped, rx_bytes;
static int32_t enc_pitch, enc_yaw;
static int estop_open, enc_fault;
/* one tick in host ns is PERIOD_NS * PPB / drift_den: whole ns per tick, the remainder carried */
static long long drift_den = PPB, drift_acc;

static void die(const char *what)
{
    fprintf(stderr, "sitl: %s: %s\n", what, strerror(errno));
    exit(2);
}

/* a whole number from the environment within [lo, hi], dflt when unset or empty; else exit 2 */
static long long env_num(const char *name, long long lo, long long hi, long long dflt)
{
    const char *s = getenv(name);
    char *end;
    long long v;
    if (!s || !*s)
        return dflt;
    errno = 0;
    v = strtoll(s, &end, 10);
    if (errno || *end || v < lo || v > hi) {
        fprintf(stderr, "sitl: %s=%s (allowed: %lld to %lld)\n", name, s, lo, hi);
        exit(2);
    }
    return v;
}

/* host ns to the next tick's deadline */
static long tick_ns(void)
{
    long long step;
    drift_acc += (long long)PERIOD_NS * PPB;
    step = drift_acc / drift_den;
    drift_acc -= step * drift_den;
    return (long)step;
}

void board_config(tdfh_mcu_config_t *cfg)
{
    cfg->wd_ms = (uint16_t)env_num("TDFH_SITL_WD_MS", 1, 255, cfg->wd_ms);
    cfg->enc_stuck_ms = (uint16_t)env_num("TDFH_SITL_ENC_STUCK_MS", 0, 60000, cfg->enc_stuck_ms);
    cfg->pitch_cpr = cfg->yaw_cpr = (uint32_t)env_num("TDFH_SITL_CPR", 16, 16777215, cfg->pitch_cpr);
    cfg->seq0 = (uint16_t)env_num("TDFH_SITL_SEQ0", 0, 65535, cfg->seq0);
    t0_us = (uint32_t)env_num("TDFH_SITL_T0_US", 0, 4294967295ll, 0);
    drift_den = PPB + env_num("TDFH_SITL_DRIFT_PPB", -DRIFT_PPB_MAX, DRIFT_PPB_MAX, 0);
}

static void set_raw(int fd)
{
    struct termios t;
    if (tcgetattr(fd, &t) == 0) {
        cfmakeraw(&t);
        (void)tcsetattr(fd, TCSANOW, &t);
    }
}

static void open_serial(void)
{
    const char *path = getenv("TDFH_SITL_SERIAL");
    if (path && *path) {
        serial_fd = open(path, O_RDWR | O_NOCTTY | O_NONBLOCK | O_CLOEXEC);
        if (serial_fd < 0)
            die(path);
        set_raw(serial_fd);
        return;
    }
    serial_fd = posix_openpt(O_RDWR | O_NOCTTY | O_NONBLOCK);
    if (serial_fd < 0 || grantpt(serial_fd) || unlockpt(serial_fd))
        die("posix_openpt");
    {
        /* held open so that the master never reads EIO while no daemon has the pty open */
        int slave = open(ptsname(serial_fd), O_RDWR | O_NOCTTY);
        if (slave < 0)
            die("pty slave");
        set_raw(slave);
        fprintf(stderr, "sitl: serial pty %s\n", ptsname(serial_fd));
    }
}

static void world_take(const uint8_t *d)
{
    enc_pitch = (int32_t)((uint32_t)d[0] | (uint32_t)d[1] << 8 | (uint32_t)d[2] << 16 | (uint32_t)d[3] << 24);
    enc_yaw = (int32_t)((uint32_t)d[4] | (uint32_t)d[5] << 8 | (uint32_t)d[6] << 16 | (uint32_t)d[7] << 24);
    estop_open = d[8] ? 1 : 0;
    enc_fault = d[9] ? 1 : 0;
}

/* drain the world's datagrams, keeping the newest; exits when the world has gone */
static void world_poll(void)
{
    uint8_t d[WORLD_IN_LEN + 4];
    ssize_t n;
    if (world_fd < 0)
        return;
    for (;;) {
        n = recv(world_fd, d, sizeof d, MSG_DONTWAIT);
        if (n == WORLD_IN_LEN && d[10] <= 1u) {
            world_take(d);
            if (d[10] == 0u)
                world_count++;
        }
        else if (n == 0)
            exit(0);
        else if (n < 0) {
            if (errno == EAGAIN || errno == EWOULDBLOCK)
                return;
            if (errno == EINTR)
                continue;
            exit(0);
        } else {
            fprintf(stderr, "sitl: world datagram of %ld bytes, kind %u (want %d bytes, kind 0 or 1)\n",
                    (long)n, n > 10 ? (unsigned)d[10] : 0u, WORLD_IN_LEN);
            exit(2);
        }
    }
}

/* before tick k: the world's answer to tick k - WORLD_AHEAD at least (at most WORLD_WAIT_MS; else
 * the tick runs on the last inputs). The few ticks of slack let the firmware keep its clock through
 * the world's jitter (one wake-up of the world can answer several ticks); on a quiet host the
 * answer to the last tick is there first. */
static void world_wait(void)
{
    int waited_ms = 0;
    world_poll();
    while (world_fd >= 0 && world_count + WORLD_AHEAD < tick_count + 1u && waited_ms < WORLD_WAIT_MS) {
        struct pollfd p;
        struct timespec t1, t2;
        p.fd = world_fd;
        p.events = POLLIN;
        clock_gettime(CLOCK_MONOTONIC, &t1);
        if (poll(&p, 1, WORLD_WAIT_MS - waited_ms) != 1)
            return;
        world_poll(); /* an answer, or an input change (then wait on for the answer) */
        clock_gettime(CLOCK_MONOTONIC, &t2);
        waited_ms += (int)((t2.tv_sec - t1.tv_sec) * 1000 + (t2.tv_nsec - t1.tv_nsec) / 1000000);
    }
}

void board_init(uint16_t servo_center_us)
{
    long long fd = env_num("TDFH_SITL_WORLD", 0, 1 << 20, -1);
    (void)servo_center_us;
    open_serial();
    if (fd >= 0) {
        struct pollfd p;
        world_fd = (int)fd;
        p.fd = world_fd;
        p.events = POLLIN;
        if (poll(&p, 1, 5000) != 1) {
            fprintf(stderr, "sitl: no datagram from the world (fd %d) within 5 s\n", world_fd);
            exit(2);
        }
        world_poll();
    }
    clock_gettime(CLOCK_MONOTONIC, &deadline);
}

int board_tick_pending(void)
{
    if (tick_due) {
        tick_due = 0;
        return 1;
    }
    deadline.tv_nsec += tick_ns();
    if (deadline.tv_nsec >= 1000000000L) {
        deadline.tv_nsec -= 1000000000L;
        deadline.tv_sec++;
    }
    {
        /* behind its deadlines (the world was late), the board runs the missed ticks at most 4 to
         * the millisecond: fast enough to catch up, slow enough that the host's commands, which the
         * catch-up's frames call for, reach it in between (back to back, 50 ticks of its watchdog
         * would pass in about a millisecond with no command able to arrive) */
        struct timespec wake = last_tick;
        wake.tv_nsec += CATCH_UP_GAP_NS;
        if (wake.tv_nsec >= 1000000000L) {
            wake.tv_nsec -= 1000000000L;
            wake.tv_sec++;
        }
        if (wake.tv_sec < deadline.tv_sec || (wake.tv_sec == deadline.tv_sec && wake.tv_nsec < deadline.tv_nsec))
            wake = deadline;
        while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &wake, NULL) == EINTR)
            ;
    }
    {
        struct timespec now;
        long late;
        clock_gettime(CLOCK_MONOTONIC, &now);
        late = (long)(now.tv_sec - deadline.tv_sec) * 1000000000L + (now.tv_nsec - deadline.tv_nsec);
        if (late > CATCH_UP_NS) { /* the host was away: the missed ticks are skipped, not run */
            skipped += (uint32_t)(late / PERIOD_NS);
            deadline = now;
        }
        last_tick = now;
    }
    world_wait();
    /* the bytes that came during the sleep and the wait are read (main.c's receive) before this
     * tick runs: a command the world relayed before its answer reaches this tick */
    tick_due = 1;
    return 0;
}

uint32_t board_micros(void) { return t0_us + tick_count * 1000u; }

void board_encoders(int32_t *pitch, int32_t *yaw)
{
    world_poll(); /* an input change that came since the wait */
    *pitch = enc_pitch;
    *yaw = enc_yaw;
}

int board_estop_open(void) { return estop_open; }

int board_encoder_fault(void) { return enc_fault; }

void board_set_pulses(uint16_t mr_us, uint16_t tr_us, uint16_t servo_us)
{
    uint8_t d[WORLD_OUT_LEN];
    uint32_t k = tick_count++;
    struct timespec now;
    uint64_t ns;
    int i;
    clock_gettime(CLOCK_MONOTONIC, &now);
    ns = (uint64_t)now.tv_sec * 1000000000u + (uint64_t)now.tv_nsec;
    for (i = 0; i < 8; i++)
        d[12 + i] = (uint8_t)(ns >> (8 * i));
    for (i = 0; i < 4; i++)
        d[20 + i] = (uint8_t)(rx_bytes >> (8 * i));
    d[0] = (uint8_t)k;
    d[1] = (uint8_t)(k >> 8);
    d[2] = (uint8_t)(k >> 16);
    d[3] = (uint8_t)(k >> 24);
    d[4] = (uint8_t)mr_us;
    d[5] = (uint8_t)(mr_us >> 8);
    d[6] = (uint8_t)tr_us;
    d[7] = (uint8_t)(tr_us >> 8);
    d[8] = (uint8_t)servo_us;
    d[9] = (uint8_t)(servo_us >> 8);
    d[10] = (uint8_t)(skipped > 0xFFFFu ? 0xFFu : skipped);
    d[11] = (uint8_t)(skipped > 0xFFFFu ? 0xFFu : skipped >> 8);
    if (world_fd >= 0 && send(world_fd, d, sizeof d, MSG_DONTWAIT | MSG_NOSIGNAL) < 0 &&
        errno != EAGAIN && errno != EWOULDBLOCK)
        exit(0); /* the world has gone */
}

size_t board_serial_read(uint8_t *buf, size_t cap)
{
    ssize_t n = read(serial_fd, buf, cap);
    if (n <= 0)
        return 0u; /* EAGAIN, or no peer on the pty: nothing received */
    rx_bytes += (uint32_t)n;
    return (size_t)n;
}

void board_serial_write(const uint8_t *buf, size_t n)
{
    while (n > 0) {
        ssize_t w = write(serial_fd, buf, n);
        if (w <= 0)
            return; /* a full buffer or no peer: the bytes are lost, as on a UART */
        buf += w;
        n -= (size_t)w;
    }
}

int board_can_recv(uint32_t *id, uint8_t data[8], uint8_t *dlc)
{
    (void)id;
    (void)data;
    (void)dlc;
    return 0;
}

int board_can_send(uint32_t id, const uint8_t *data, uint8_t dlc)
{
    (void)id;
    (void)data;
    (void)dlc;
    return 0;
}

void board_kick_watchdog(void) {}

uint32_t board_seed(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (uint32_t)t.tv_nsec ^ (uint32_t)getpid() << 16;
}
