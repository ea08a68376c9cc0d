/* pil_main.c: the processor-in-the-loop firmware of `pmsg-nmpc pil`: the exported
 * controller (ctrl.c) driven by the host's simulation over ARM semihosting (QEMU's
 * console), one message each way per call. Every message is PIL_IN doubles to the
 * target (a command and its arguments) and PIL_OUT doubles back, the first of them the
 * SysTick ticks the call took (the core clock: with QEMU's -icount a fixed number of
 * instructions per tick). */
#include <stdint.h>
#include <string.h>

#include "ctrl.h"

#define PIL_IN 11
#define PIL_OUT 18
#define PIL_QUIT 0
#define PIL_START 1
#define PIL_STEP 2
#define PIL_RESET_OUTER 3
#define PIL_OUTER_STEP 4
#define PIL_CALIBRATE 5

#define SYST_CSR (*(volatile uint32_t*)0xE000E010u)
#define SYST_RVR (*(volatile uint32_t*)0xE000E014u)
#define SYST_CVR (*(volatile uint32_t*)0xE000E018u)

static ctrl_state_t pil_state;
static ctrl_meas_t pil_meas;
static ctrl_out_t pil_out;
static ctrl_start_t pil_start;
static double pil_in[PIL_IN], pil_reply[PIL_OUT];
static int pil_fd_in, pil_fd_out;

static int pil_semihost(int op, void* arg) {
  register int r0 __asm("r0") = op;
  register void* r1 __asm("r1") = arg;
  __asm volatile("bkpt 0xAB" : "+r"(r0) : "r"(r1) : "memory");
  return r0;
}

static void pil_exit(void) { (void)pil_semihost(0x18, (void*)0x20026u); } /* SYS_EXIT */

static int pil_open(int mode) {
  static const char console[] = ":tt";
  uint32_t args[3];
  args[0] = (uint32_t)(uintptr_t)console;
  args[1] = (uint32_t)mode;
  args[2] = 3u;
  return pil_semihost(0x01, args); /* SYS_OPEN */
}

static void pil_read(void* buffer, uint32_t n) {
  unsigned char* p = (unsigned char*)buffer;
  while (n > 0u) {
    uint32_t args[3], left;
    args[0] = (uint32_t)pil_fd_in;
    args[1] = (uint32_t)(uintptr_t)p;
    args[2] = n;
    left = (uint32_t)pil_semihost(0x06, args); /* SYS_READ: bytes not read */
    if (left > n) pil_exit();                   /* an error */
    p += n - left; /* QEMU returns at once with what it has (perhaps nothing): again */
    n = left;
  }
}

static void pil_write(const void* buffer, uint32_t n) {
  uint32_t args[3];
  args[0] = (uint32_t)pil_fd_out;
  args[1] = (uint32_t)(uintptr_t)buffer;
  args[2] = n;
  (void)pil_semihost(0x05, args); /* SYS_WRITE */
}

/* 2 instructions per turn (subs, bne): the host's check of instructions per tick. */
static void pil_spin(uint32_t turns) {
  __asm volatile("1: subs %0, %0, #1\n\tbne 1b" : "+r"(turns) : : "cc");
}

static void pil_outer_reply(void) {
  const ctrl_outer_result_t* r = ctrl_outer_result(&pil_state);
  pil_reply[8] = r->i_ref[0];
  pil_reply[9] = r->i_ref[1];
  pil_reply[10] = r->e_int;
  pil_reply[11] = (double)r->iterations;
  pil_reply[12] = (double)r->status;
  pil_reply[13] = (double)r->applied;
}

int main(void) {
  pil_fd_in = pil_open(0);  /* "r" */
  pil_fd_out = pil_open(4); /* "w" */
  SYST_RVR = 0xFFFFFFu;
  SYST_CVR = 0u;
  SYST_CSR = 5u; /* enabled, the core clock, no interrupt */
  ctrl_init(&pil_state);
  for (;;) {
    uint32_t before, after;
    int cmd;
    pil_read(pil_in, sizeof pil_in);
    cmd = (int)pil_in[0];
    memset(pil_reply, 0, sizeof pil_reply);
    before = SYST_CVR;
    switch (cmd) {
      case PIL_START:
        pil_start.k = (long)pil_in[1];
        pil_start.v_dc = (ctrl_real)pil_in[2];
        pil_start.i_dq[0] = (ctrl_real)pil_in[3];
        pil_start.i_dq[1] = (ctrl_real)pil_in[4];
        pil_start.d_dq[0] = (ctrl_real)pil_in[5];
        pil_start.d_dq[1] = (ctrl_real)pil_in[6];
        pil_start.i_ref[0] = pil_in[7];
        pil_start.i_ref[1] = pil_in[8];
        pil_start.outer_warm = (int)pil_in[9];
        pil_start.steady = (int)pil_in[10];
        ctrl_start(&pil_state, &pil_start);
        break;
      case PIL_STEP:
        pil_meas.i_abc[0] = (ctrl_real)pil_in[1];
        pil_meas.i_abc[1] = (ctrl_real)pil_in[2];
        pil_meas.i_abc[2] = (ctrl_real)pil_in[3];
        pil_meas.theta = (ctrl_real)pil_in[4];
        pil_meas.omega_r = (ctrl_real)pil_in[5];
        pil_meas.v_dc = (ctrl_real)pil_in[6];
        pil_meas.i_load = (ctrl_real)pil_in[7];
        (void)ctrl_step(&pil_state, &pil_meas, &pil_out);
        break;
      case PIL_RESET_OUTER:
        ctrl_reset_outer(&pil_state, pil_in[1]);
        break;
      case PIL_OUTER_STEP:
        ctrl_outer_step(&pil_state, pil_in[1], pil_in[2], pil_in[3]);
        break;
      case PIL_CALIBRATE:
        pil_spin((uint32_t)pil_in[1]);
        break;
      default:
        pil_exit();
    }
    after = SYST_CVR;
    pil_reply[0] = (double)((before - after) & 0xFFFFFFu);
    if (cmd == PIL_STEP) {
      pil_reply[1] = (double)pil_out.d_now[0];
      pil_reply[2] = (double)pil_out.d_now[1];
      pil_reply[3] = (double)pil_out.i_ref[0];
      pil_reply[4] = (double)pil_out.i_ref[1];
      pil_reply[5] = pil_out.i_load;
      pil_reply[6] = (double)pil_out.gates_on;
      pil_reply[7] = (double)pil_out.outer_ran;
      pil_reply[14] = (double)ctrl_trip_cause(&pil_state);
      pil_reply[15] = ctrl_trip_value(&pil_state);
      /* the duty left for the next period (the C board's d_next): a host sampling t_d/2
       * after the carrier peak integrates the period before the next sample with it */
      pil_reply[16] = (double)pil_out.d_dq[0];
      pil_reply[17] = (double)pil_out.d_dq[1];
    }
    if (cmd == PIL_STEP || cmd == PIL_OUTER_STEP) pil_outer_reply();
    pil_write(pil_reply, sizeof pil_reply);
  }
}
