/* A plain C loop of the paper's tabular training step: the yardstick that `ems bench` times the fused
 * Numba kernel (agents/fused.py, `_episodes`) against, in the same process run.
 *
 * Per call: one episode of the cycle for each of R runs, the time loop inside the run loop, so that a run's
 * float32 Q-tables [learner][state][action] (2 x 240 x 11 in the bench: 21 KB) stay in the core's cache.
 * Per step and run it does what the kernel does, in the kernel's order and float precision:
 *   - the state index of envs.spaces.StateGrid (demand bin x SoC bin; time bins and the SoC-deviation
 *     feature when the grid constants ask for them);
 *   - the counter-based draws of agents.rng (the lowbias32 chain seed -> episode -> step -> purpose -> lane):
 *     per learner an exploration coin and a random action every step (the kernel draws both and selects
 *     without a branch), plus the LAM's Y for the random method: the same number of hashes;
 *   - epsilon-greedy proposals from the first argmax of each learner's row, then the LAM (maximum, random,
 *     or the weighted method through its per-run table of every proposal combination);
 *   - the powertrain step of ems.physics_scalar.step_scalar (SoC guard, EGU clamp, OCV and resistance
 *     interpolated on the same cell tables, current limits, power split at the DC link, cell current from
 *     the quadratic, SoC update) and reward_scalar (the paper's or the priced reward);
 *   - the finite check, then per learner the Q-learning update (agents.tabular.q_update_scalar: executed
 *     cell, or the proposal under the literal rule) with the next row's first argmax, patched when the
 *     written cell lies in that row;
 *   - the nine float64 metric sums of ems.metrics.step_sums_scalar and the float64 reward sum.
 * With floating-point contraction off (-ffp-contract=off) the results equal the kernel's bit for bit;
 * tests/test_bench.py checks the Q-tables, sums and end SoCs of a learning episode.
 *
 * What it does not do: several episodes in one call (reference.py loops), the weighted LAM without its
 * table (the kernel's snap search; `ems bench` runs with the table), SIMD or fast-math. Where the kernel
 * follows Python semantics this file uses the plain C idiom with the same result: uint32_t arithmetic for
 * the hash (the kernel masks uint64 values), `h % n` for the random action (the kernel's float64 remainder),
 * a compare instead of `%` for the next step's index, a plain scan for the argmax (the kernel's four
 * interleaved scans were no faster here). The runs are split into equal contiguous chunks over `n_threads`
 * POSIX threads (the caller's thread takes the first), as Numba's prange splits them over its threads.
 */

#include <math.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>

/* indices into the physics constants (ems.physics_scalar.step_constants) and the grid constants
 * (envs.spaces.StateGrid.scalar_constants); reference.py checks them against those modules */
enum {
    K_SOC_REF, K_GUARD_KW, K_EGU_MAX_KW, K_IDIS_MAX_A, K_ICHG_MAX_A, K_CAP_AS, K_DT_S, K_SCALE, K_INV_SCALE, K_B2,
    K_B1, K_B0_KW, K_R_INI_KW, K_MU_SOC_KW, K_UNMET_PENALTY, K_GRID_N, K_PRICED, K_EQ_S0, K_EQ_K, K_REF_MODE,
    N_PHYSICS
};
enum { G_P_MIN, G_P_SCALE, G_S_MIN, G_S_SCALE, G_DEVIATION, G_TIME_BINS, N_GRID };
#define N_SUMS 9
#define MAX_LEARNERS 8

/* the order of the purposes in agents.rng.Purpose */
enum { PURPOSE_EXPLORE = 1, PURPOSE_RANDOM_ACTION = 2, PURPOSE_LAM = 3 };

typedef struct {
    int64_t n_runs, n_learners, n_states, n_actions, n_steps;
    float *q;                  /* [R][L][S][A] */
    const float *demand_kw;    /* [T] */
    const float *progress;     /* [T] */
    const float *soc_drop;     /* [R] SoC_ref - SoC0 */
    const int64_t *seeds;      /* [R] */
    const float *soc0;         /* [R] */
    const float *gamma;        /* [R] */
    const int64_t *lam_method; /* [R] 0 maximum, 1 random, 2 weighted (through lam_table) */
    const double *threshold;   /* [R] */
    const double *theta;       /* [R][L] this episode's exploration rates */
    const float *lr;           /* [R] this episode's learning rates */
    int64_t episode;           /* 1-based */
    const float *levels_kw;    /* [A] */
    const float *physics;      /* [N_PHYSICS] */
    const float *grid;         /* [N_GRID] */
    const float *ocv_V;        /* [GRID_N + 1] */
    const float *res_ohm;      /* [GRID_N + 1] */
    int64_t power_bins, soc_bins, guard_action;
    int explore, learn, literal;
    const uint8_t *lam_table;  /* [R][A^L] */
    int64_t lam_table_cols;
    double *out_sums;          /* [R][N_SUMS] */
    double *out_soc_end;       /* [R] */
    double *out_reward;        /* [R] */
    int64_t *out_bad;          /* [R] bad_offset + the step where SoC or reward stopped being finite, else -1;
                                  a run already marked is skipped */
    int64_t bad_offset;
} Batch;

static inline float min_f(float a, float b) { return b < a ? b : a; } /* Python's min(a, b) */
static inline float max_f(float a, float b) { return b > a ? b : a; } /* Python's max(a, b) */

/* Copies of the hash of agents.rng and of the state index, each named with its original; tests/test_copies.py
 * compiles this file into a harness and checks each against its original. */

/* agents.rng.mix32 */
static inline uint32_t mix32(uint32_t x) {
    x ^= x >> 16;
    x *= 0x7FEB352Du;
    x ^= x >> 15;
    x *= 0x846CA68Bu;
    return x ^ (x >> 16);
}

/* agents.rng._absorb */
static inline uint32_t absorb(uint32_t h, int64_t v) { return mix32((h ^ (uint32_t)v) + 0x9E3779B9u); }

/* agents.rng.seed_hash */
static inline uint32_t seed_hash(int64_t seed) { return mix32((uint32_t)seed + 0x9E3779B9u); }

/* agents.rng.to_index */
static inline int64_t draw_index(uint32_t h, int64_t n) { return h % (uint32_t)n; }

/* agents.rng.to_uniform */
static inline double uniform(uint32_t h) { return (double)(h >> 8) * (1.0 / 16777216.0); }

/* ems.physics_scalar.soc_reference_scalar: the reward's SoC reference by its mode (K_REF_MODE) */
static inline float soc_reference(float mode, float soc_ref, float soc0, float soc_drop, float prog) {
    if (mode == 1.0f) return soc_ref;
    if (mode == 2.0f) return soc_ref + prog;
    return soc0 + soc_drop * prog;
}

/* as the twin envs.spaces.state_index_scalar, on the same grid constants */
/* envs.spaces.StateGrid.index */
static inline int64_t state_index(float p_dem, float soc, float ref, float prog, const float *g, int64_t power_bins,
                                  int64_t soc_bins) {
    float x = g[G_DEVIATION] == 1.0f ? soc - ref : soc;
    float pb = floorf((p_dem - g[G_P_MIN]) * g[G_P_SCALE]);
    float sb = floorf((x - g[G_S_MIN]) * g[G_S_SCALE]);
    pb = min_f(max_f(pb, 0.0f), (float)(power_bins - 1));
    sb = min_f(max_f(sb, 0.0f), (float)(soc_bins - 1));
    int64_t code = (int64_t)pb * soc_bins + (int64_t)sb;
    float n_time = g[G_TIME_BINS];
    if (n_time > 1.0f) {
        float tb = min_f(max_f(floorf(prog * n_time), 0.0f), n_time - 1.0f);
        code = code * (int64_t)n_time + (int64_t)tb;
    }
    return code;
}

static inline int64_t first_argmax(const float *row, int64_t n) {
    int64_t best = 0;
    float value = row[0];
    for (int64_t a = 1; a < n; a++) {
        if (row[a] > value) {
            value = row[a];
            best = a;
        }
    }
    return best;
}

typedef struct {
    float soc_next, reward;
    int guard;
    double m[N_SUMS];
} Step;

/* One powertrain step and its reward, operation for operation as ems.physics_scalar.step_scalar and
 * reward_scalar, with the step terms of ems.metrics.step_sums_scalar. */
static inline void powertrain_step(float soc, float p_dem, float cmd, float ref, const float *k, const float *ocv_tab,
                                   const float *res_tab, Step *out) {
    const float zero = 0.0f, one = 1.0f;
    int guard = soc < k[K_SOC_REF];
    float egu_req = guard ? k[K_GUARD_KW] : cmd;
    egu_req = min_f(max_f(egu_req, zero), k[K_EGU_MAX_KW]);
    float n = k[K_GRID_N];
    float x = min_f(max_f(soc, zero), one) * n;
    float fi = min_f(floorf(x), n - one);
    float f = x - fi;
    int64_t i = (int64_t)fi;
    float ocv = ocv_tab[i] + f * (ocv_tab[i + 1] - ocv_tab[i]);
    float res = res_tab[i] + f * (res_tab[i + 1] - res_tab[i]);
    float i_dis = min_f(k[K_IDIS_MAX_A], (max_f(soc, zero) * k[K_CAP_AS]) / k[K_DT_S]);
    i_dis = min_f(i_dis, ocv / (2.0f * res));
    float i_chg = min_f(k[K_ICHG_MAX_A], (max_f(one - soc, zero) * k[K_CAP_AS]) / k[K_DT_S]);
    float p_dis = (ocv * i_dis - (res * i_dis) * i_dis) * k[K_SCALE];
    float p_chg = (ocv * i_chg + (res * i_chg) * i_chg) * k[K_SCALE];
    float batt_req = p_dem - egu_req;
    float batt = min_f(max_f(batt_req, -p_chg), p_dis);
    float unmet = max_f(batt_req - p_dis, zero);
    float surplus = max_f(-p_chg - batt_req, zero);
    float egu = egu_req - surplus;
    float p_cell = batt * k[K_INV_SCALE];
    float disc = max_f(ocv * ocv - (4.0f * res) * p_cell, zero);
    float current = (2.0f * p_cell) / (ocv + sqrtf(disc));
    float soc_next = min_f(max_f(soc - (current * k[K_DT_S]) / k[K_CAP_AS], zero), one);
    float chem = (ocv * current) * k[K_SCALE];
    float loss_b = ((res * current) * current) * k[K_SCALE];
    float fuel = egu > zero ? ((k[K_B2] * egu + k[K_B1]) * egu + k[K_B0_KW]) : zero;
    float loss_e = fuel - egu;
    float below = max_f(k[K_SOC_REF] - soc, zero);
    float cost = k[K_PRICED] == 1.0f ? fuel + (k[K_EQ_S0] + k[K_EQ_K] * (ref - soc)) * chem : loss_e + loss_b;
    float dt = k[K_DT_S];
    out->soc_next = soc_next;
    out->reward = ((k[K_R_INI_KW] - cost) - k[K_MU_SOC_KW] * below) - k[K_UNMET_PENALTY] * unmet;
    out->guard = guard;
    out->m[0] = (double)(fuel * dt);
    out->m[1] = (double)(chem * dt);
    out->m[2] = (double)((p_dem - unmet) * dt);
    out->m[3] = (double)(unmet * dt);
    out->m[4] = (double)(surplus * dt);
    out->m[5] = (double)(loss_e * dt);
    out->m[6] = (double)(loss_b * dt);
    out->m[7] = soc < k[K_SOC_REF] ? 1.0 : 0.0;
    out->m[8] = (unmet > zero || surplus > zero) ? 1.0 : 0.0;
}

static void run_one(const Batch *b, int64_t r) {
    if (b->out_bad[r] >= 0) return;
    const int64_t L = b->n_learners, S = b->n_states, A = b->n_actions, T = b->n_steps;
    const float *k = b->physics, *g = b->grid;
    float *qr = b->q + r * L * S * A;
    const double *theta = b->theta + r * L;
    int64_t props[MAX_LEARNERS], greedy[MAX_LEARNERS];
    float pq[MAX_LEARNERS];
    double s[N_SUMS] = {0};
    double reward_sum = 0.0;
    uint32_t h_ep = absorb(seed_hash(b->seeds[r]), b->episode);
    float soc = b->soc0[r];
    const float lr = b->lr[r], gamma = b->gamma[r];
    const float ref_mode = k[K_REF_MODE];  /* 0: SoC0 along the clock, 1: SoC_ref, 2: SoC_ref plus the clock */
    float ref = soc_reference(ref_mode, k[K_SOC_REF], b->soc0[r], b->soc_drop[r], b->progress[0]);
    int64_t state = state_index(b->demand_kw[0], soc, ref, b->progress[0], g, b->power_bins, b->soc_bins);
    for (int64_t l = 0; l < L; l++) greedy[l] = first_argmax(qr + (l * S + state) * A, A);
    for (int64_t t = 0; t < T; t++) {
        uint32_t h_t = absorb(h_ep, t);
        for (int64_t l = 0; l < L; l++) {
            int64_t a = greedy[l];
            if (b->explore) {
                double u = uniform(absorb(absorb(h_t, PURPOSE_EXPLORE), l));
                int64_t a_rand = draw_index(absorb(absorb(h_t, PURPOSE_RANDOM_ACTION), l), A);
                a = u < theta[l] ? a_rand : a;
            }
            props[l] = a;
            pq[l] = qr[(l * S + state) * A + a];
        }
        int64_t action;
        if (L == 1) {
            action = props[0];
        } else if (b->lam_method[r] == 0) { /* maximum */
            int64_t best = 0;
            for (int64_t l = 1; l < L; l++)
                if (pq[l] > pq[best]) best = l;
            action = props[best];
        } else if (b->lam_method[r] == 1) { /* random */
            double y = uniform(absorb(absorb(h_t, PURPOSE_LAM), 0));
            if (L == 2) {
                action = y >= b->threshold[r] ? props[0] : props[1];
            } else {
                int64_t i = (int64_t)(y * (double)L);
                action = props[i < L - 1 ? i : L - 1];
            }
        } else { /* weighted, through the table */
            int64_t code = props[0];
            for (int64_t l = 1; l < L; l++) code = code * A + props[l];
            action = b->lam_table[r * b->lam_table_cols + code];
        }
        float p_dem = b->demand_kw[t];
        Step st;
        powertrain_step(soc, p_dem, b->levels_kw[action], ref, k, b->ocv_V, b->res_ohm, &st);
        for (int m = 0; m < N_SUMS; m++) s[m] += st.m[m];
        if (!(isfinite(st.soc_next) && isfinite(st.reward))) {
            b->out_bad[r] = b->bad_offset + t;
            break;
        }
        int64_t executed = st.guard ? b->guard_action : action;
        int64_t t_next = t + 1 < T ? t + 1 : 0;
        float ref_next = soc_reference(ref_mode, k[K_SOC_REF], b->soc0[r], b->soc_drop[r], b->progress[t_next]);
        int64_t next_state = state_index(b->demand_kw[t_next], st.soc_next, ref_next, b->progress[t_next], g,
                                         b->power_bins, b->soc_bins);
        for (int64_t l = 0; l < L; l++) {
            float *row = qr + (l * S + state) * A;
            const float *nrow = qr + (l * S + next_state) * A;
            int64_t nbest = first_argmax(nrow, A);
            if (b->learn) {
                float next_max = nrow[nbest];
                float target = st.reward + gamma * next_max;
                float current = row[executed];
                int64_t cell = b->literal ? props[l] : executed;
                float value = (b->literal ? row[cell] : current) + lr * (target - current);
                row[cell] = value;
                if (next_state == state) { /* the written cell is in the next row: keep its first argmax exact */
                    if (cell == nbest) {
                        if (value < next_max) nbest = first_argmax(nrow, A);
                    } else if (value > next_max || (value == next_max && cell < nbest)) {
                        nbest = cell;
                    }
                }
            }
            greedy[l] = nbest;
        }
        reward_sum += (double)st.reward;
        soc = st.soc_next;
        state = next_state;
        ref = ref_next;
    }
    for (int m = 0; m < N_SUMS; m++) b->out_sums[r * N_SUMS + m] = s[m];
    b->out_soc_end[r] = (double)soc;
    b->out_reward[r] = reward_sum;
}

typedef struct {
    const Batch *b;
    int64_t begin, end;
} Chunk;

static void *run_chunk(void *arg) {
    const Chunk *c = (const Chunk *)arg;
    for (int64_t r = c->begin; r < c->end; r++) run_one(c->b, r);
    return NULL;
}

/* One episode of every run, in place on q. Returns 0, or -1 for arguments it cannot run (too many learners,
 * a weighted LAM without its table, no threads). */
int tabular_episode(const Batch *b, int n_threads) {
    if (b->n_learners < 1 || b->n_learners > MAX_LEARNERS || n_threads < 1) return -1;
    for (int64_t r = 0; r < b->n_runs; r++)
        if (b->n_learners > 1 && b->lam_method[r] == 2 && b->lam_table == NULL) return -1;
    if (n_threads > b->n_runs) n_threads = (int)(b->n_runs > 0 ? b->n_runs : 1);
    Chunk chunks[64];
    pthread_t threads[64];
    if (n_threads > 64) n_threads = 64;
    for (int i = 0; i < n_threads; i++) {
        chunks[i].b = b;
        chunks[i].begin = b->n_runs * i / n_threads;
        chunks[i].end = b->n_runs * (i + 1) / n_threads;
    }
    int started = 0;
    for (int i = 1; i < n_threads; i++) {
        if (pthread_create(&threads[i], NULL, run_chunk, &chunks[i]) != 0) break;
        started = i;
    }
    for (int i = started + 1; i < n_threads; i++) run_chunk(&chunks[i]); /* threads that did not start */
    run_chunk(&chunks[0]);
    for (int i = 1; i <= started; i++) pthread_join(threads[i], NULL);
    return 0;
}

int64_t batch_struct_size(void) { return (int64_t)sizeof(Batch); }
