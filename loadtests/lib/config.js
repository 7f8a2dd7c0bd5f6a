// What a load test is told, from the environment (`k6 run -e NAME=value`, or the runner),
// and the k6 options of each scenario with the thresholds that encode the SLOs: `k6 run`
// exits non-zero (99) when one breaks.

const env = __ENV;

function number(name, fallback) {
  const value = env[name];
  if (value === undefined || value === '') return fallback;
  const parsed = Number(value);
  if (!Number.isFinite(parsed) || parsed < 0) {
    throw new Error(`${name}=${value}: expected a non-negative number`);
  }
  return parsed;
}

function rates(name, fallback) {
  const parsed = (env[name] || fallback).split(',').map((r) => Number(r.trim()));
  if (!parsed.length || parsed.some((r) => !Number.isFinite(r) || r <= 0)) {
    throw new Error(`${name}=${env[name]}: expected comma-separated positive rates (asks/s)`);
  }
  return parsed;
}

export const SCENARIOS = ['smoke', 'steady', 'ramp', 'burst', 'soak'];
export const SCENARIO = env.SCENARIO || 'smoke';
if (!SCENARIOS.includes(SCENARIO)) {
  throw new Error(`SCENARIO=${SCENARIO}: expected one of ${SCENARIOS.join(', ')}`);
}

export const BASE_URL = (env.BASE_URL || 'http://127.0.0.1:8080').replace(/\/$/, '');
/** API keys, comma-separated: each virtual user keeps one (`__VU` modulo their number). */
export const API_KEYS = (env.API_KEYS || env.API_KEY || '').split(',').filter((k) => k);
if (!API_KEYS.length) throw new Error('set API_KEYS (or API_KEY): the gateway keys to ask with');

export const config = {
  rate: number('RATE', 1), // asks/s of steady, soak, and burst's baseline
  duration: env.DURATION || (SCENARIO === 'soak' ? '30m' : '2m'),
  rampRates: rates('RAMP_RATES', '0.5,1,2,3,4,6'),
  stageSeconds: number('STAGE_S', 60), // how long ramp holds each rate
  burstFactor: number('BURST_FACTOR', 6),
  burstSeconds: number('BURST_S', 15),
  expectedRunSeconds: number('EXPECTED_RUN_S', 30), // sizes the pool of virtual users
  maxVUs: number('MAX_VUS', 2000),
  sloE2eP95Ms: number('SLO_E2E_P95_MS', 60000),
  sloFirstEventP95Ms: number('SLO_FIRST_EVENT_P95_MS', 2000),
  maxErrorRate: number('MAX_ERROR_RATE', 0.01),
  badShare: number('BAD_SHARE', 0), // share of iterations that send a bad request instead
  resumeShare: number('RESUME_SHARE', 0.5), // stream.js: share of streams dropped and resumed
  dropAfterMs: number('DROP_AFTER_MS', 1000), // stream.js: when a dropped stream is dropped
  streamShare: number('STREAM_SHARE', 0.5), // chat.js: share of `stream: true` requests
  followUps: number('FOLLOW_UPS', 2), // sessions.js: follow-up questions per session
  timeoutS: number('RUN_TIMEOUT_S', 300), // the runs' options.timeout_s; requests wait longer
  results: env.RESULTS_DIR || '.', // must exist: k6 makes no folder
};

/** Whether iteration `i` is one of a `share` of them, spread evenly (none at 0, all at 1). */
export function spread(i, share) {
  return Math.floor((i + 1) * share) > Math.floor(i * share);
}

/** Iteration `i`'s place among the good ones (those not sent bad, at BAD_SHARE). */
export function goodIndex(i) {
  return i - Math.floor((i + 1) * config.badShare);
}

export function apiKey() {
  return API_KEYS[(__VU || 0) % API_KEYS.length];
}

// k6 takes whole iterations per time unit: rates are given per 100 s, in steps of 0.01/s.
const PER = 100;
const perUnit = (rate) => Math.round(rate * PER);

/** The stages of `ramp`: each rate reached in 5 s, then held for STAGE_S. */
export function rampStages() {
  return config.rampRates.flatMap((rate) => [
    { target: perUnit(rate), duration: '5s' },
    { target: perUnit(rate), duration: `${config.stageSeconds}s` },
  ]);
}

/** Which ramp rate an iteration started at `elapsedMs` into the scenario belongs to. */
export function rampStage(elapsedMs) {
  const span = (5 + config.stageSeconds) * 1000;
  const index = Math.min(Math.floor(elapsedMs / span), config.rampRates.length - 1);
  return String(config.rampRates[index]);
}

/** Enough virtual users for runs of the expected length, and more (up to MAX_VUS) as
 * they slow down: an arrival-rate test short of users drops iterations, not load. */
function vus(peakRate) {
  const expected = Math.ceil(peakRate * config.expectedRunSeconds) + 5;
  const longest = Math.ceil(peakRate * (config.timeoutS + 30)) + 5;
  return {
    preAllocatedVUs: Math.min(expected, config.maxVUs),
    maxVUs: Math.min(Math.max(expected, longest), config.maxVUs),
  };
}

function executor() {
  const { rate } = config;
  switch (SCENARIO) {
    case 'smoke':
      return { executor: 'shared-iterations', vus: 2, iterations: 8, maxDuration: '60s' };
    case 'steady':
    case 'soak':
      return {
        executor: 'constant-arrival-rate',
        rate: perUnit(rate),
        timeUnit: `${PER}s`,
        duration: config.duration,
        ...vus(rate),
      };
    case 'ramp':
      return {
        executor: 'ramping-arrival-rate',
        startRate: 0,
        timeUnit: `${PER}s`,
        stages: rampStages(),
        ...vus(Math.max(...config.rampRates)),
      };
    case 'burst': {
      const peak = rate * config.burstFactor;
      return {
        executor: 'ramping-arrival-rate',
        startRate: perUnit(rate),
        timeUnit: `${PER}s`,
        stages: [
          { target: perUnit(rate), duration: '30s' },
          { target: perUnit(peak), duration: '1s' },
          { target: perUnit(peak), duration: `${config.burstSeconds}s` },
          { target: perUnit(rate), duration: '1s' },
          { target: perUnit(rate), duration: '30s' },
        ],
        ...vus(peak),
      };
    }
  }
  throw new Error(`no executor for ${SCENARIO}`);
}

/** What must hold in every scenario: each is a bug, whatever the load. */
const ALWAYS = {
  // A 5xx other than an overload 503 with Retry-After is a bug.
  server_errors: ['count==0'],
  // Every 429 and 503 says when to come back.
  refusals_without_retry_after: ['count==0'],
  // Each bad request gets its own 4xx, whatever else is going on.
  bad_wrong_status: ['count==0'],
  // An admitted run (a 200) that did not complete with an answer.
  admitted_incomplete: ['count==0'],
};

/** The SLOs: what a release must hold at the load it is tested at. */
function slos(extra) {
  return {
    ...ALWAYS,
    ask_duration: [`p(95)<${config.sloE2eP95Ms}`],
    failed: [`rate<${config.maxErrorRate}`],
    http_5xx: ['count==0'],
    ...extra,
  };
}

/** A smoke: the suite end to end, a few cold asks on whatever machine runs it. It holds
 * what is a bug at any speed; its latencies are reported against the SLOs, not held: they
 * say nothing of speed (`steady` does). */
function smokeThresholds() {
  return { ...ALWAYS, failed: [`rate<${config.maxErrorRate}`], http_5xx: ['count==0'] };
}

/** A burst: refusals (and their queueing) are its point; not one 5xx, even an overload 503. */
function burstThresholds(extra) {
  return { ...ALWAYS, http_5xx: ['count==0'], ...extra };
}

function rampThresholds(extra) {
  // Past the knee the SLOs break by design: ramp reports each stage (a threshold that
  // always holds makes k6 keep the stage's sub-metric) and the knee, and fails on bugs only.
  const stages = {};
  for (const rate of config.rampRates) {
    for (const part of ['queue', 'policy', 'tools']) stages[`run_${part}_time{stage:${rate}}`] = ['max>=0'];
    stages[`ask_duration{stage:${rate}}`] = ['max>=0'];
    stages[`failed{stage:${rate}}`] = ['rate>=0'];
    stages[`requests{stage:${rate}}`] = ['count>=0'];
  }
  return { ...ALWAYS, ...stages, ...extra };
}

/** k6 options for SCENARIO; `extra`: the script's own SLO thresholds. */
export function options(extra = {}) {
  const thresholds =
    { smoke: smokeThresholds, ramp: rampThresholds, burst: burstThresholds }[SCENARIO] || slos;
  return {
    scenarios: { [SCENARIO]: { ...executor(), gracefulStop: `${config.timeoutS + 30}s` } },
    thresholds: thresholds(extra),
    summaryTrendStats: ['avg', 'min', 'med', 'p(95)', 'p(99)', 'max', 'count'],
    discardResponseBodies: false,
  };
}
