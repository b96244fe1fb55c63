/*
 * A fake libcomedi.so.0 for the tests: the libcomedi calls rtloop's DAQ driver makes (drivers/comedi.py),
 * with comedilib's C signatures, answered by a PCI-1716 card that is not there. It mirrors the card
 * emulator of sim_backends/virtual/daq.py (subdevices, ranges, maxdata, names, range choice), so the
 * real ctypes back-end, and compiled code calling the C functions by address, run end to end without a card.
 *
 * Wiring: a loopback. AI channel 0 reads the voltage last written to AO channel 0 (0 V before any write);
 * AI channel 1 reads a fixed voltage; the other AI channels read 0 V.
 *
 * Environment, read at each comedi_open (the library is loaded once per process, so every open is a freshly
 * powered card and one loaded copy serves every test):
 *   FAKE_COMEDI_AI1_V=volts          AI channel 1's voltage (default 0.5)
 *   FAKE_COMEDI_FAIL_READ_AFTER=N    comedi_data_read fails (-1, errno EIO) after N successful reads
 *   FAKE_COMEDI_FAIL_WRITE_AFTER=M   the same for comedi_data_write
 *
 * Build: cc -O2 -shared -fPIC -o libcomedi.so.0 fake_comedi.c -lm
 * Not thread-safe, like a comedi handle.
 */

#include <errno.h>
#include <math.h>
#include <stdlib.h>
#include <string.h>

/* no fused multiply-add (on targets that have one, e.g. -march=haswell or aarch64): lib/range.c and
 * drivers/protocols/comedi.py round after every operation, and the conversions must agree to the last bit */
#if defined(__clang__)
#pragma STDC FP_CONTRACT OFF
#elif defined(__GNUC__)
#pragma GCC optimize("fp-contract=off")
#endif

/* ---- comedilib's types and constants (comedi.h, comedilib.h), declared here: no comedi headers needed */
typedef unsigned int lsampl_t;

typedef struct {
    double min;
    double max;
    unsigned int unit;
} comedi_range;

typedef struct comedi_t_struct comedi_t;

enum comedi_oor_behavior { COMEDI_OOR_NUMBER = 0, COMEDI_OOR_NAN };

#define COMEDI_SUBD_AI 1
#define COMEDI_SUBD_AO 2
#define COMEDI_SUBD_DI 3
#define COMEDI_SUBD_DO 4
#define AREF_DIFF 2
#define UNIT_volt 0

/* the exported API, declared before use so -Wmissing-prototypes stays quiet */
comedi_t *comedi_open(const char *filename);
int comedi_close(comedi_t *it);
const char *comedi_get_board_name(comedi_t *it);
const char *comedi_get_driver_name(comedi_t *it);
int comedi_find_subdevice_by_type(comedi_t *it, int type, unsigned int start_subdevice);
int comedi_get_n_channels(comedi_t *it, unsigned int subdevice);
lsampl_t comedi_get_maxdata(comedi_t *it, unsigned int subdevice, unsigned int chan);
int comedi_get_n_ranges(comedi_t *it, unsigned int subdevice, unsigned int chan);
comedi_range *comedi_get_range(comedi_t *it, unsigned int subdevice, unsigned int chan, unsigned int range);
int comedi_find_range(comedi_t *it, unsigned int subdevice, unsigned int chan, unsigned int unit, double min,
                      double max);
int comedi_data_read(comedi_t *it, unsigned int subd, unsigned int chan, unsigned int range,
                     unsigned int aref, lsampl_t *data);
int comedi_data_write(comedi_t *it, unsigned int subd, unsigned int chan, unsigned int range,
                      unsigned int aref, lsampl_t data);
int comedi_errno(void);
const char *comedi_strerror(int errnum);
double comedi_to_phys(lsampl_t data, const comedi_range *rng, lsampl_t maxdata);
lsampl_t comedi_from_phys(double data, const comedi_range *rng, lsampl_t maxdata);
enum comedi_oor_behavior comedi_set_global_oor_behavior(enum comedi_oor_behavior behavior);
unsigned long fake_comedi_reads(void);
unsigned long fake_comedi_writes(void);
unsigned int fake_comedi_last_code(unsigned int chan);

/* ---- the card: the same tables, in the same order, as sim_backends/virtual/daq.py */
#define MAXDATA_16BIT 0xFFFFu
#define N_AO 2
#define N_ELEMS(a) (sizeof(a) / sizeof((a)[0]))

static comedi_range ai_ranges[] = {
    {-10.0, 10.0, UNIT_volt}, {-5.0, 5.0, UNIT_volt}, {-2.5, 2.5, UNIT_volt},
    {-1.25, 1.25, UNIT_volt}, {-0.625, 0.625, UNIT_volt}, {0.0, 10.0, UNIT_volt},
    {0.0, 5.0, UNIT_volt},    {0.0, 2.5, UNIT_volt},      {0.0, 1.25, UNIT_volt},
};
static comedi_range ao_ranges[] = {
    {0.0, 5.0, UNIT_volt}, {0.0, 10.0, UNIT_volt}, {-5.0, 5.0, UNIT_volt}, {-10.0, 10.0, UNIT_volt},
};
static comedi_range dio_ranges[] = {{0.0, 5.0, UNIT_volt}};

struct subdevice {
    int type;
    unsigned int n_channels;
    lsampl_t maxdata;
    comedi_range *ranges;
    unsigned int n_ranges;
};

static const struct subdevice subdevices[] = {
    {COMEDI_SUBD_AI, 16, MAXDATA_16BIT, ai_ranges, N_ELEMS(ai_ranges)},
    {COMEDI_SUBD_AO, N_AO, MAXDATA_16BIT, ao_ranges, N_ELEMS(ao_ranges)},
    {COMEDI_SUBD_DI, 16, 1, dio_ranges, N_ELEMS(dio_ranges)},
    {COMEDI_SUBD_DO, 16, 1, dio_ranges, N_ELEMS(dio_ranges)},
};
#define N_SUBDEVICES ((unsigned int)N_ELEMS(subdevices))

/* the one device; comedi_t is opaque to callers, so its handle is simply this struct's address */
struct comedi_t_struct {
    int is_open;
    double ai1_v;
    long fail_read_after; /* < 0: never fail */
    long fail_write_after;
    unsigned long reads, writes;       /* calls since open */
    unsigned long ok_reads, ok_writes; /* successful calls since open */
    lsampl_t ao_codes[N_AO];           /* the DAC holds the last code written */
    double ao_volts[N_AO];             /* ... and its voltage, on the range it was written with */
};

static comedi_t card;
static int last_error;
static enum comedi_oor_behavior oor_behavior = COMEDI_OOR_NAN; /* libcomedi's default */

static int fail(int err) {
    last_error = err;
    errno = err;
    return -1;
}

static long env_count(const char *name) {
    const char *s = getenv(name);
    char *end;
    long n;
    if (s == NULL || *s == '\0')
        return -1;
    n = strtol(s, &end, 10);
    return (*end == '\0' && n >= 0) ? n : -1; /* anything else: no fault */
}

static double env_volts(const char *name, double fallback) {
    const char *s = getenv(name);
    char *end;
    double v;
    if (s == NULL || *s == '\0')
        return fallback;
    v = strtod(s, &end);
    return *end == '\0' ? v : fallback;
}

/* a valid open handle, subdevice and channel (and range, when range_index is not NULL) */
static int valid(const comedi_t *it, unsigned int subd, unsigned int chan, const unsigned int *range_index) {
    if (it != &card || !card.is_open || subd >= N_SUBDEVICES)
        return 0;
    if (chan >= subdevices[subd].n_channels)
        return 0;
    return range_index == NULL || *range_index < subdevices[subd].n_ranges;
}

/* ---- conversion: lib/range.c's operations in its order, so results agree with it to the last bit */
static double code_to_volts(lsampl_t data, const comedi_range *rng, lsampl_t maxdata) {
    double x = data;
    x /= maxdata;
    x *= rng->max - rng->min;
    x += rng->min;
    return x;
}

double comedi_to_phys(lsampl_t data, const comedi_range *rng, lsampl_t maxdata) {
    if (rng == NULL || maxdata == 0)
        return NAN;
    if (oor_behavior == COMEDI_OOR_NAN && (data == 0 || data == maxdata))
        return NAN; /* an end code may be clipped */
    return code_to_volts(data, rng, maxdata);
}

lsampl_t comedi_from_phys(double data, const comedi_range *rng, lsampl_t maxdata) {
    double s;
    if (rng == NULL || maxdata == 0)
        return 0;
    s = (data - rng->min) / (rng->max - rng->min) * maxdata;
    if (s < 0)
        return 0;
    if (s > maxdata)
        return maxdata;
    if (isnan(s)) /* converting nan to an integer is undefined in C; 0 as drivers/protocols/comedi.py */
        return 0;
    return (lsampl_t)floor(s + 0.5);
}

enum comedi_oor_behavior comedi_set_global_oor_behavior(enum comedi_oor_behavior behavior) {
    enum comedi_oor_behavior previous = oor_behavior;
    oor_behavior = behavior;
    return previous;
}

/* ---- device */
comedi_t *comedi_open(const char *filename) {
    if (filename == NULL || strncmp(filename, "/dev/comedi", strlen("/dev/comedi")) != 0) {
        fail(ENOENT);
        return NULL;
    }
    memset(&card, 0, sizeof card);
    card.is_open = 1;
    card.ai1_v = env_volts("FAKE_COMEDI_AI1_V", 0.5);
    card.fail_read_after = env_count("FAKE_COMEDI_FAIL_READ_AFTER");
    card.fail_write_after = env_count("FAKE_COMEDI_FAIL_WRITE_AFTER");
    last_error = 0;
    return &card;
}

int comedi_close(comedi_t *it) {
    if (it != &card || !card.is_open)
        return fail(EBADF);
    card.is_open = 0;
    return 0;
}

const char *comedi_get_board_name(comedi_t *it) {
    if (it != &card || !card.is_open) {
        fail(EBADF);
        return NULL;
    }
    return "pci1716";
}

const char *comedi_get_driver_name(comedi_t *it) {
    if (it != &card || !card.is_open) {
        fail(EBADF);
        return NULL;
    }
    return "adv_pci1710"; /* the comedi kernel driver that serves the PCI-171x cards */
}

int comedi_find_subdevice_by_type(comedi_t *it, int type, unsigned int start_subdevice) {
    unsigned int i;
    if (it != &card || !card.is_open)
        return fail(EBADF);
    for (i = start_subdevice; i < N_SUBDEVICES; i++)
        if (subdevices[i].type == type)
            return (int)i;
    return fail(ENODEV);
}

int comedi_get_n_channels(comedi_t *it, unsigned int subdevice) {
    if (!valid(it, subdevice, 0, NULL))
        return fail(EINVAL);
    return (int)subdevices[subdevice].n_channels;
}

lsampl_t comedi_get_maxdata(comedi_t *it, unsigned int subdevice, unsigned int chan) {
    if (!valid(it, subdevice, chan, NULL)) {
        fail(EINVAL);
        return 0;
    }
    return subdevices[subdevice].maxdata;
}

int comedi_get_n_ranges(comedi_t *it, unsigned int subdevice, unsigned int chan) {
    if (!valid(it, subdevice, chan, NULL))
        return fail(EINVAL);
    return (int)subdevices[subdevice].n_ranges;
}

comedi_range *comedi_get_range(comedi_t *it, unsigned int subdevice, unsigned int chan, unsigned int range) {
    if (!valid(it, subdevice, chan, &range)) {
        fail(EINVAL);
        return NULL;
    }
    return &subdevices[subdevice].ranges[range];
}

/* the narrowest range of that unit containing [min, max], or -1 (the emulator's and lib/range.c's rule) */
int comedi_find_range(comedi_t *it, unsigned int subdevice, unsigned int chan, unsigned int unit, double min,
                      double max) {
    const struct subdevice *sd;
    const comedi_range *r, *b = NULL;
    int best = -1;
    unsigned int i;
    if (!valid(it, subdevice, chan, NULL))
        return fail(EINVAL);
    sd = &subdevices[subdevice];
    for (i = 0; i < sd->n_ranges; i++) {
        r = &sd->ranges[i];
        if (r->unit != unit || !(r->min <= min && r->max >= max)) /* written so a nan bound matches nothing */
            continue;
        if (b == NULL || r->max - r->min < b->max - b->min) {
            best = (int)i;
            b = r;
        }
    }
    return best;
}

/* the voltage at AI channel chan now */
static double ai_volts(unsigned int chan) {
    if (chan == 0)
        return card.ao_volts[0]; /* loopback from AO channel 0 */
    if (chan == 1)
        return card.ai1_v;
    return 0.0;
}

int comedi_data_read(comedi_t *it, unsigned int subd, unsigned int chan, unsigned int range,
                     unsigned int aref, lsampl_t *data) {
    const struct subdevice *sd;
    if (it == &card)
        card.reads++;
    if (data == NULL || !valid(it, subd, chan, &range))
        return fail(EINVAL);
    sd = &subdevices[subd];
    if (sd->type == COMEDI_SUBD_AO) { /* reading an AO channel back: the DAC's held code */
        *data = card.ao_codes[chan];
        return 1;
    }
    if (sd->type != COMEDI_SUBD_AI)
        return fail(EINVAL);
    if (aref == AREF_DIFF && chan % 2 == 1) /* differential inputs pair on even channels */
        return fail(EINVAL);
    if (card.fail_read_after >= 0 && card.ok_reads >= (unsigned long)card.fail_read_after)
        return fail(EIO);
    card.ok_reads++;
    /* the ADC: nearest code, saturating at 0 and maxdata */
    *data = comedi_from_phys(ai_volts(chan), &sd->ranges[range], sd->maxdata);
    return 1;
}

int comedi_data_write(comedi_t *it, unsigned int subd, unsigned int chan, unsigned int range,
                      unsigned int aref, lsampl_t data) {
    const struct subdevice *sd;
    (void)aref; /* an AO channel has no analog reference to choose on this card */
    if (it == &card)
        card.writes++;
    if (!valid(it, subd, chan, &range))
        return fail(EINVAL);
    sd = &subdevices[subd];
    if (sd->type != COMEDI_SUBD_AO || data > sd->maxdata)
        return fail(EINVAL);
    if (card.fail_write_after >= 0 && card.ok_writes >= (unsigned long)card.fail_write_after)
        return fail(EIO);
    card.ok_writes++;
    card.ao_codes[chan] = data;
    /* the DAC's voltage, ends included: what the wire carries is a number, never "possibly clipped" */
    card.ao_volts[chan] = code_to_volts(data, &sd->ranges[range], sd->maxdata);
    return 1;
}

int comedi_errno(void) { return last_error; }

const char *comedi_strerror(int errnum) { return strerror(errnum); }

/* ---- for the tests */
unsigned long fake_comedi_reads(void) { return card.reads; }

unsigned long fake_comedi_writes(void) { return card.writes; }

unsigned int fake_comedi_last_code(unsigned int chan) { return chan < N_AO ? card.ao_codes[chan] : 0u; }
