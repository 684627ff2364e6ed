/*
 * Board layer for the ST Nucleo-F446RE (STM32F446RE, Cortex-M4F), register level, no vendor HAL.
 * Register addresses and bits: RM0390 (STM32F446xx reference manual).
 *
 *   clock     HSI 16 MHz -> PLL 168 MHz; APB1 42 MHz (timers 84 MHz), APB2 84 MHz
 *   tick      SysTick 1 kHz; board_micros() from the tick count and SysTick->VAL
 *   pitch     TIM2 (32 bit) encoder mode x4 on PA15 (CH1) / PB3 (CH2), AF1
 *   yaw       TIM5 (32 bit) encoder mode x4 on PA0 (CH1) / PA1 (CH2), AF2
 *   PWM       TIM3 50 Hz, 1 us steps, preloaded: CH1 PA6 main-rotor ESC, CH2 PA7 tail-rotor ESC,
 *             CH3 PB0 tilt servo, AF2
 *   e-stop    PB5 input with pull-up: the normally closed loop holds it low, open = high
 *   serial    USART2 PA2/PA3 AF7 (the ST-LINK virtual COM port), 921600 8N1, RX and TX interrupts
 *   CAN       CAN1 PB8 (RX) / PB9 (TX) AF9, 1 Mbit/s, external transceiver (e.g. SN65HVD230)
 *   watchdog  IWDG, about 64 ms
 */
#include "../board.h"

#include <stdint.h>

#define REG(addr) (*(volatile uint32_t *)(uintptr_t)(addr))

/* bases */
#define RCC 0x40023800u
#define FLASH_R 0x40023C00u
#define PWR 0x40007000u
#define GPIOA 0x40020000u
#define GPIOB 0x40020400u
#define TIM2 0x40000000u
#define TIM3 0x40000400u
#define TIM5 0x40000C00u
#define USART2 0x40004400u
#define CAN1 0x40006400u
#define IWDG 0x40003000u
#define SYST_CSR 0xE000E010u
#define SYST_RVR 0xE000E014u
#define SYST_CVR 0xE000E018u
#define NVIC_ISER1 0xE000E104u
#define UID0 0x1FFF7A10u

/* RCC */
#define RCC_CR (RCC + 0x00u)
#define RCC_PLLCFGR (RCC + 0x04u)
#define RCC_CFGR (RCC + 0x08u)
#define RCC_AHB1ENR (RCC + 0x30u)
#define RCC_APB1ENR (RCC + 0x40u)

/* GPIO */
#define MODER 0x00u
#define PUPDR 0x0Cu
#define IDR 0x10u
#define AFRL 0x20u
#define AFRH 0x24u

/* TIM */
#define CR1 0x00u
#define SMCR 0x08u
#define EGR 0x14u
#define CCMR1 0x18u
#define CCMR2 0x1Cu
#define CCER 0x20u
#define CNT 0x24u
#define PSC 0x28u
#define ARR 0x2Cu
#define CCR1 0x34u
#define CCR2 0x38u
#define CCR3 0x3Cu

/* USART */
#define U_SR (USART2 + 0x00u)
#define U_DR (USART2 + 0x04u)
#define U_BRR (USART2 + 0x08u)
#define U_CR1 (USART2 + 0x0Cu)
#define USART2_IRQ 38u

#define SYSCLK_HZ 168000000u
#define TICKS_PER_US (SYSCLK_HZ / 1000000u)

static volatile uint32_t ms_count;
static volatile uint32_t tick_flag;

/* byte rings (single producer, single consumer: the interrupt and the main loop) */
#define RING 256u
static volatile uint8_t rx_buf[RING], tx_buf[RING];
static volatile uint32_t rx_head, rx_tail, tx_head, tx_tail;

static void gpio_af(uint32_t port, uint32_t pin, uint32_t af)
{
    REG(port + MODER) = (REG(port + MODER) & ~(3u << (2u * pin))) | (2u << (2u * pin));
    if (pin < 8u)
        REG(port + AFRL) = (REG(port + AFRL) & ~(15u << (4u * pin))) | (af << (4u * pin));
    else
        REG(port + AFRH) = (REG(port + AFRH) & ~(15u << (4u * (pin - 8u)))) | (af << (4u * (pin - 8u)));
}

static void clock_168mhz(void)
{
    REG(RCC_APB1ENR) |= 1u << 28;                                  /* PWREN */
    REG(PWR) |= 3u << 14;                                          /* VOS scale 1 */
    REG(FLASH_R) = 5u | (1u << 8) | (1u << 9) | (1u << 10);         /* 5 WS, prefetch, caches */
    REG(RCC_PLLCFGR) = 16u | (336u << 6) | (0u << 16) | (0u << 22) | (7u << 24); /* HSI/16*336/2 */
    REG(RCC_CR) |= 1u << 24;                                       /* PLLON */
    while (!(REG(RCC_CR) & (1u << 25)))
        ;
    REG(RCC_CFGR) = (5u << 10) | (4u << 13) | 2u;                  /* APB1 /4, APB2 /2, SW = PLL */
    while (((REG(RCC_CFGR) >> 2) & 3u) != 2u)
        ;
}

static void encoder_timer(uint32_t tim)
{
    REG(tim + SMCR) = 3u;                        /* encoder mode 3: both edges of both channels */
    REG(tim + CCMR1) = 1u | (1u << 8) | (3u << 4) | (3u << 12); /* CC1S = TI1, CC2S = TI2, filter */
    REG(tim + CCER) = 0u;
    REG(tim + ARR) = 0xFFFFFFFFu;
    REG(tim + CNT) = 0u;
    REG(tim + CR1) = 1u;
}

void board_config(tdfh_mcu_config_t *cfg) { (void)cfg; /* the defaults of main.c */ }

void board_init(uint16_t servo_center_us)
{
    clock_168mhz();
    REG(RCC_AHB1ENR) |= 1u | 2u;                                   /* GPIOA, GPIOB */
    REG(RCC_APB1ENR) |= 1u | 2u | 8u | (1u << 17) | (1u << 25);     /* TIM2, TIM3, TIM5, USART2, CAN1 */

    /* PWM first, so the ESCs see 800 us from the first frame: the signal is never off */
    gpio_af(GPIOA, 6u, 2u);
    gpio_af(GPIOA, 7u, 2u);
    gpio_af(GPIOB, 0u, 2u);
    REG(TIM3 + PSC) = 84u - 1u;                                    /* 1 MHz */
    REG(TIM3 + ARR) = 20000u - 1u;                                 /* 20 ms */
    REG(TIM3 + CCMR1) = (6u << 4) | (1u << 3) | (6u << 12) | (1u << 11); /* PWM1, preload */
    REG(TIM3 + CCMR2) = (6u << 4) | (1u << 3);
    board_set_pulses(800u, 800u, servo_center_us);
    REG(TIM3 + CCER) = 1u | (1u << 4) | (1u << 8);
    REG(TIM3 + EGR) = 1u;
    REG(TIM3 + CR1) = 1u | (1u << 7);                              /* ARPE */

    gpio_af(GPIOA, 15u, 1u);
    gpio_af(GPIOB, 3u, 1u);
    encoder_timer(TIM2);
    gpio_af(GPIOA, 0u, 2u);
    gpio_af(GPIOA, 1u, 2u);
    encoder_timer(TIM5);

    REG(GPIOB + MODER) &= ~(3u << 10);                             /* PB5 input */
    REG(GPIOB + PUPDR) = (REG(GPIOB + PUPDR) & ~(3u << 10)) | (1u << 10); /* pull-up */

    gpio_af(GPIOA, 2u, 7u);
    gpio_af(GPIOA, 3u, 7u);
    REG(U_BRR) = (5u << 4) | 6u;                                   /* 42 MHz / (8 * 5.75) */
    REG(U_CR1) = (1u << 15) | (1u << 13) | (1u << 5) | (1u << 3) | (1u << 2); /* OVER8 UE RXNEIE TE RE */
    REG(NVIC_ISER1) = 1u << (USART2_IRQ - 32u);

    gpio_af(GPIOB, 8u, 9u);
    gpio_af(GPIOB, 9u, 9u);
    REG(CAN1 + 0x000u) = 1u;                                       /* INRQ */
    while (!(REG(CAN1 + 0x004u) & 1u))
        ;
    REG(CAN1 + 0x01Cu) = (0u << 24) | (1u << 20) | (10u << 16) | 2u; /* 1 Mbit/s: 14 tq, 85.7 % */
    REG(CAN1 + 0x200u) |= 1u;                                      /* filter init */
    REG(CAN1 + 0x204u) |= 1u;                                      /* bank 0: list mode */
    REG(CAN1 + 0x20Cu) &= ~1u;                                     /* 16 bit */
    REG(CAN1 + 0x240u) = ((0x140u << 5) << 16) | (0x100u << 5);
    REG(CAN1 + 0x244u) = ((0x150u << 5) << 16) | (0x150u << 5);
    REG(CAN1 + 0x21Cu) |= 1u;
    REG(CAN1 + 0x200u) &= ~1u;
    REG(CAN1 + 0x000u) = 0u;                                       /* leave init */

    REG(IWDG + 0x00u) = 0x5555u;
    REG(IWDG + 0x04u) = 0u;                                        /* /4: 8 kHz */
    REG(IWDG + 0x08u) = 512u;                                      /* 64 ms */
    REG(IWDG + 0x00u) = 0xCCCCu;

    REG(SYST_RVR) = SYSCLK_HZ / 1000u - 1u;
    REG(SYST_CVR) = 0u;
    REG(SYST_CSR) = 7u;                                            /* core clock, interrupt, on */
}

void SysTick_Handler(void);
void SysTick_Handler(void)
{
    ms_count++;
    tick_flag = 1u;
}

void USART2_IRQHandler(void);
void USART2_IRQHandler(void)
{
    uint32_t sr = REG(U_SR);
    if (sr & ((1u << 5) | (1u << 3))) {                            /* RXNE or overrun */
        uint8_t b = (uint8_t)REG(U_DR);
        uint32_t next = (rx_head + 1u) % RING;
        if (next != rx_tail) {
            rx_buf[rx_head] = b;
            rx_head = next;
        }
    }
    if ((sr & (1u << 7)) && (REG(U_CR1) & (1u << 7))) {            /* TXE with TXEIE */
        if (tx_tail != tx_head) {
            REG(U_DR) = tx_buf[tx_tail];
            tx_tail = (tx_tail + 1u) % RING;
        } else {
            REG(U_CR1) &= ~(1u << 7);
        }
    }
}

int board_tick_pending(void)
{
    if (!tick_flag)
        return 0;
    tick_flag = 0u;
    return 1;
}

uint32_t board_micros(void)
{
    uint32_t ms, val;
    do {
        ms = ms_count;
        val = REG(SYST_CVR);
    } while (ms != ms_count);
    return ms * 1000u + (SYSCLK_HZ / 1000u - 1u - val) / TICKS_PER_US;
}

void board_encoders(int32_t *pitch, int32_t *yaw)
{
    uint32_t p = REG(TIM2 + CNT), y = REG(TIM5 + CNT);
    *pitch = (p & 0x80000000u) ? -(int32_t)(~p) - 1 : (int32_t)p;
    *yaw = (y & 0x80000000u) ? -(int32_t)(~y) - 1 : (int32_t)y;
}

int board_estop_open(void) { return (REG(GPIOB + IDR) >> 5) & 1u ? 1 : 0; }

int board_encoder_fault(void) { return 0; /* plain quadrature inputs cannot tell */ }

void board_set_pulses(uint16_t mr_us, uint16_t tr_us, uint16_t servo_us)
{
    REG(TIM3 + CCR1) = mr_us;
    REG(TIM3 + CCR2) = tr_us;
    REG(TIM3 + CCR3) = servo_us;
}

size_t board_serial_read(uint8_t *buf, size_t cap)
{
    size_t n = 0;
    while (n < cap && rx_tail != rx_head) {
        buf[n++] = rx_buf[rx_tail];
        rx_tail = (rx_tail + 1u) % RING;
    }
    return n;
}

void board_serial_write(const uint8_t *buf, size_t n)
{
    size_t i;
    for (i = 0; i < n; i++) {
        uint32_t next = (tx_head + 1u) % RING;
        if (next == tx_tail)
            break; /* full: the frame is cut, the host's decoder drops it and counts it */
        tx_buf[tx_head] = buf[i];
        tx_head = next;
    }
    REG(U_CR1) |= 1u << 7;                                         /* TXEIE */
}

int board_can_recv(uint32_t *id, uint8_t data[8], uint8_t *dlc)
{
    uint32_t lo, hi, i;
    if (!(REG(CAN1 + 0x00Cu) & 3u))                                /* FMP0 */
        return 0;
    *id = REG(CAN1 + 0x1B0u) >> 21;
    *dlc = (uint8_t)(REG(CAN1 + 0x1B4u) & 15u);
    lo = REG(CAN1 + 0x1B8u);
    hi = REG(CAN1 + 0x1BCu);
    for (i = 0; i < 4u; i++) {
        data[i] = (uint8_t)(lo >> (8u * i));
        data[i + 4u] = (uint8_t)(hi >> (8u * i));
    }
    REG(CAN1 + 0x00Cu) |= 1u << 5;                                 /* RFOM0 */
    return 1;
}

int board_can_send(uint32_t id, const uint8_t *data, uint8_t dlc)
{
    uint32_t tsr = REG(CAN1 + 0x008u), box, lo = 0, hi = 0, i, mb;
    if (!(tsr & (7u << 26)))                                       /* no empty mailbox */
        return 0;
    box = (tsr >> 24) & 3u;                                        /* CODE: next empty mailbox */
    mb = CAN1 + 0x180u + 0x10u * box;
    for (i = 0; i < 4u && i < dlc; i++)
        lo |= (uint32_t)data[i] << (8u * i);
    for (i = 4u; i < 8u && i < dlc; i++)
        hi |= (uint32_t)data[i] << (8u * (i - 4u));
    REG(mb + 0x4u) = dlc;
    REG(mb + 0x8u) = lo;
    REG(mb + 0xCu) = hi;
    REG(mb) = (id << 21) | 1u;                                     /* standard id, TXRQ */
    return 1;
}

void board_kick_watchdog(void) { REG(IWDG + 0x00u) = 0xAAAAu; }

uint32_t board_seed(void) { return REG(UID0) ^ REG(UID0 + 4u) ^ REG(UID0 + 8u) ^ REG(SYST_CVR); }
