// The pages in Chromium (puppeteer-core) with axe-core; run by tests/browser.sh, which starts
// the service and passes its address and keys in the environment. Prints one line per check
// and exits 1 if any failed.
'use strict';
const fs = require('fs');
const path = require('path');

const M = process.env.GCDS_NODE_MODULES;
const puppeteer = require(path.join(M, 'puppeteer-core'));
const axeSource = fs.readFileSync(path.join(M, 'axe-core', 'axe.min.js'), 'utf8');
const BASE = process.env.GCDS_BASE;
const KEYS = {
  integration: process.env.GCDS_INTEGRATION,
  clinician: process.env.GCDS_CLINICIAN,
  auditor: process.env.GCDS_AUDITOR,
};
const ROOT = path.join(__dirname, '..');
const HOSTILE = '<script>alert(1)</script><img src=x onerror=alert(2)>';

let failures = 0;
function check(ok, what, detail) {
  console.log(`${ok ? 'ok  ' : 'FAIL'} ${what}${!ok && detail !== undefined ? ': ' + JSON.stringify(detail) : ''}`);
  if (!ok) failures += 1;
}

async function api(method, p, role, body) {
  const headers = { Authorization: `Bearer ${KEYS[role]}` };
  if (body) headers['Content-Type'] = 'application/json';
  const r = await fetch(BASE + p, { method, headers, body: body ? JSON.stringify(body) : undefined });
  const text = await r.text();
  let json = null;
  try { json = JSON.parse(text); } catch (_) { /* not JSON */ }
  return { status: r.status, json, text };
}

function example(name) {
  return JSON.parse(fs.readFileSync(path.join(ROOT, 'examples', name), 'utf8'));
}

// Every time of a window moved to another UTC offset (the same instants).
function withOffset(w, offset) {
  const sign = offset[0] === '-' ? -1 : 1;
  const minutes = sign * (Number(offset.slice(1, 3)) * 60 + Number(offset.slice(4, 6)));
  const shift = (iso) => {
    const d = new Date(new Date(iso).getTime() + minutes * 60000);
    return d.toISOString().replace(/\.\d{3}Z$/, offset);
  };
  const out = JSON.parse(JSON.stringify(w));
  out.decision_time = shift(out.decision_time);
  for (const k of ['glucose', 'insulin', 'nutrition']) for (const r of out[k] || []) r.time = shift(r.time);
  return out;
}

async function post(window, patientId) {
  const r = await api('POST', '/v1/recommendations', 'integration', { ...window, patient_id: patientId });
  if (r.status !== 201) throw new Error(`posting ${patientId}: ${r.status} ${r.text}`);
  return r.json.id;
}

function lookup(json, dotted) {
  return dotted.split('.').reduce((v, k) => (v === undefined || v === null ? undefined : v[/^\d+$/.test(k) ? Number(k) : k]), json);
}

// The ward's zone the service was started with (tests/browser.sh: --time-zone).
const ZONE = process.env.GCDS_TIME_ZONE;

// "YYYY-MM-DD HH:MM CST": an instant on the ward's clock, by the browser's own time-zone
// database (an independent one: the service uses jiff's).
function localIn(instant) {
  const parts = Object.fromEntries(new Intl.DateTimeFormat('en-US', {
    timeZone: ZONE, year: 'numeric', month: '2-digit', day: '2-digit', hour: '2-digit', minute: '2-digit',
    hourCycle: 'h23', timeZoneName: 'short',
  }).formatToParts(new Date(instant)).map((p) => [p.type, p.value]));
  return `${parts.year}-${parts.month}-${parts.day} ${parts.hour}:${parts.minute} ${parts.timeZoneName}`;
}

async function login(page, role) {
  await page.goto(`${BASE}/ui/login`);
  await page.type('#key', KEYS[role]);
  const [resp] = await Promise.all([page.waitForNavigation(), page.click('button[type=submit]')]);
  return resp;
}

// Every [data-field] (a number or a time) and [data-text] (a text) on the page against the
// record's JSON. A time is shown on the ward's clock with its zone, with the date or without,
// whatever offset the window was sent in.
async function compareNumbers(page, detail, label) {
  const fields = await page.$$eval('[data-field]', (els) =>
    els.map((e) => ({ path: e.dataset.field, scale: e.dataset.scale, text: e.textContent.trim(), datetime: e.getAttribute('datetime') })));
  const texts = await page.$$eval('[data-text]', (els) => els.map((e) => ({ path: e.dataset.text, text: e.textContent.trim() })));
  const wrong = texts.filter((t) => lookup(detail, t.path) !== t.text).map((t) => ({ ...t, want: lookup(detail, t.path) }));
  for (const f of fields) {
    const want = lookup(detail, f.path);
    if (f.datetime !== null) {
      const local = typeof want === 'string' ? localIn(want) : '';
      if (typeof want !== 'string' || new Date(f.datetime).getTime() !== new Date(want).getTime() || (f.text !== local && f.text !== local.slice(11))) {
        wrong.push({ ...f, want });
      }
    } else {
      const got = parseFloat(f.text);
      const scale = f.scale ? Number(f.scale) : 1;
      const tol = f.scale ? 0.05 + 1e-9 : 1e-9;
      if (typeof want !== 'number' || !(Math.abs(got - want * scale) <= tol)) wrong.push({ ...f, want });
    }
  }
  check(wrong.length === 0 && texts.length > 0, `${label}: all ${fields.length} numbers and times and ${texts.length} texts on the page equal the record's JSON`, wrong.slice(0, 5));
  return fields.map((f) => f.path);
}

// Text boxes of the picture: none overlaps another, none sits in a data area, the legend is
// clear of the data.
async function checkPicture(page, label) {
  const g = await page.$eval('svg.advice-chart', (svg) => {
    const box = (e) => { const b = e.getBoundingClientRect(); return { x: b.left, y: b.top, w: b.width, h: b.height, t: e.textContent.trim() }; };
    return {
      texts: [...svg.querySelectorAll('text')].map(box).filter((b) => b.w > 0 && b.h > 0 && b.t !== ''),
      areas: [...svg.querySelectorAll('rect.data-area')].map(box),
      legend: box(svg.querySelector('rect.legend-area')),
    };
  });
  // Boxes meet when they share more than a pixel each way (glyph boxes include line spacing).
  const meet = (a, b) => Math.min(a.x + a.w, b.x + b.w) - Math.max(a.x, b.x) > 1 && Math.min(a.y + a.h, b.y + b.h) - Math.max(a.y, b.y) > 1;
  const overlaps = [];
  for (let i = 0; i < g.texts.length; i++) for (let j = i + 1; j < g.texts.length; j++) {
    if (meet(g.texts[i], g.texts[j])) overlaps.push([g.texts[i].t, g.texts[j].t]);
  }
  check(g.texts.length > 20 && overlaps.length === 0, `${label}: the picture's ${g.texts.length} texts do not overlap`, overlaps);
  const inData = g.texts.filter((t) => g.areas.some((a) => meet(t, a))).map((t) => t.t);
  check(g.areas.length === 2 && inData.length === 0, `${label}: no text inside a data area`, inData);
  check(!g.areas.some((a) => meet(g.legend, a)), `${label}: the legend is outside the data areas`);
}

async function axe(page, url, label) {
  await page.setBypassCSP(true); // only to inject axe itself; the pages' own CSP is checked elsewhere
  const resp = await page.goto(url);
  await page.evaluate(axeSource);
  const result = await page.evaluate(() => axe.run(document, { resultTypes: ['violations'] }));
  const bad = result.violations.filter((v) => v.impact === 'serious' || v.impact === 'critical');
  check(bad.length === 0, `axe on ${label} (${resp.status()}): no serious or critical violation`, bad.map((v) => `${v.id}: ${v.nodes.map((n) => n.target.join(' ')).slice(0, 3).join(', ')}`));
}

(async () => {
  const typical = example('window-typical.json');
  const typicalId = await post(withOffset(typical, '+02:00'), 'bed-12');
  const lowId = await post(example('window-low.json'), 'bed-14');
  const unavailableId = await post(example('window-no-insulin.json'), 'bed-15');
  const recentLowId = await post(example('window-recent-low-mmol.json'), 'bed-16');
  // The second review's states, made from the typical window: a decimal slip on the pump (40 for
  // 4.0 U/h), a last reading 5 h old, a BG of 41 now.
  const slipped = JSON.parse(JSON.stringify(typical));
  slipped.insulin[slipped.insulin.length - 1].rate_u_per_h = 40.0;
  const slipId = await post(slipped, 'bed-17');
  const staleId = await post({ ...typical, decision_time: '2026-03-02T19:00:00Z' }, 'bed-18');
  const low41 = JSON.parse(JSON.stringify(typical));
  low41.glucose[low41.glucose.length - 1].value = 41;
  const low41Id = await post(low41, 'bed-19');
  const hostileId = await post(typical, HOSTILE);
  await post(typical, 'bed-12');

  const browser = await puppeteer.launch({
    executablePath: process.env.GCDS_CHROMIUM,
    headless: true,
    args: ['--no-sandbox', '--disable-gpu', '--font-render-hinting=none'],
  });
  const dialogs = [];
  const watch = (page) => page.on('dialog', async (d) => { dialogs.push(d.message()); await d.dismiss(); });
  try {
    // An integration key does not log in.
    const anon = await browser.createBrowserContext();
    const p0 = await anon.newPage();
    const refused = await login(p0, 'integration');
    check(refused.status() === 403 && (await p0.content()).includes('integration key'), 'an integration key cannot log in');
    check((await p0.cookies()).every((c) => c.name !== 'gcds_session'), 'no session cookie for an integration key');
    await anon.close();

    // The clinician.
    const ctx = await browser.createBrowserContext();
    const page = await ctx.newPage();
    watch(page);
    await page.setViewport({ width: 1440, height: 900 });
    const home = await login(page, 'clinician');
    check(home.status() === 200 && page.url() === `${BASE}/ui`, 'the clinician logs in to the start page');
    const cookie = (await page.cookies()).find((c) => c.name === 'gcds_session');
    check(cookie && cookie.httpOnly && cookie.secure && cookie.sameSite === 'Strict', 'the session cookie is HttpOnly, Secure and SameSite=Strict', cookie);
    const csp = home.headers()['content-security-policy'] || '';
    check(csp.includes("default-src 'none'") && !csp.includes('unsafe-inline') && !csp.includes('script-src'), 'the CSP allows no script', csp);

    // The patient's list.
    await page.type('#patient_id', 'bed-12');
    await Promise.all([page.waitForNavigation(), page.click('form[role=search] button')]);
    const rows = await page.$$eval('main table tbody tr', (trs) => trs.length);
    check(page.url().endsWith('/ui/patients/bed-12') && rows === 2, "the patient's list shows both recommendations", { url: page.url(), rows });

    // One recommendation: every number against the JSON.
    const resp = await page.goto(`${BASE}/ui/recommendations/${typicalId}`);
    check(resp.status() === 200, 'the recommendation page opens');
    const detail = (await api('GET', `/v1/recommendations/${typicalId}`, 'clinician')).json;
    const paths = await compareNumbers(page, detail, 'typical (+02:00)');
    const need = ['protocol.rate_u_per_h', 'lqg.rate_u_per_h', 'protocol.next_check_at', 'lqg.next_check_at', 'lqg.paper_rate_u_per_h',
      'lqg.risk.lqg.p_below_70_before_next_check', 'lqg.risk.protocol.p_below_80_before_next_check', 'model.params.beta_mg_dl_per_u',
      'window.glucose.0.value', 'audit.sequence'];
    check(need.every((n) => paths.includes(n)), 'the page shows both rates, next checks, risks, parameters, the data and the sequence', need.filter((n) => !paths.includes(n)));
    const axisTitle = await page.$$eval('svg.advice-chart text', (ts) => ts.map((t) => t.textContent.trim()).find((t) => t.startsWith('clock time')));
    check(axisTitle === `clock time (${ZONE}, CST = UTC-06:00)`, 'the picture shows the ward\'s clock, its zone named once (the window was sent in +02:00)', axisTitle);
    await checkPicture(page, 'picture at 1440 px');
    await page.screenshot({ path: path.join(ROOT, 'docs/ui/recommendation-1440.png') });
    const chart = await page.$('.chart');
    await chart.screenshot({ path: path.join(ROOT, 'docs/ui/chart.png') });
    await page.setViewport({ width: 768, height: 1024 });
    await page.goto(`${BASE}/ui/recommendations/${typicalId}`);
    await checkPicture(page, 'picture at 768 px');
    const wide = await page.evaluate(() => document.documentElement.scrollWidth);
    check(wide <= 768, 'nothing is wider than a 768 px tablet', wide);
    await page.screenshot({ path: path.join(ROOT, 'docs/ui/recommendation-768.png') });
    await page.setViewport({ width: 1440, height: 900 });

    for (const [id, label] of [[lowId, 'low BG'], [unavailableId, 'model unavailable']]) {
      await page.goto(`${BASE}/ui/recommendations/${id}`);
      await compareNumbers(page, (await api('GET', `/v1/recommendations/${id}`, 'clinician')).json, label);
      await checkPicture(page, `picture, ${label}`);
    }
    check((await page.content()).includes('No model advice'), 'an unavailable model advice says so');

    // A recent low sent in mmol/L: every number still equals the JSON (mg/dL); the words are in
    // mmol/L with mg/dL beside, name the low and its time on the ward's clock, and carry no
    // model jargon outside the folded details.
    await page.goto(`${BASE}/ui/recommendations/${recentLowId}`);
    const lowDetail = (await api('GET', `/v1/recommendations/${recentLowId}`, 'clinician')).json;
    await compareNumbers(page, lowDetail, 'recent low in mmol/L');
    await checkPicture(page, 'picture, recent low in mmol/L');
    const nurseText = await page.$eval('main', (m) => {
      const c = m.cloneNode(true);
      c.querySelectorAll('details.model-details, svg').forEach((d) => d.remove());
      return c.textContent.replace(/\s+/g, ' ');
    });
    const lowAt = localIn('2026-03-02T13:30:00Z').slice(11);
    check(nurseText.includes(`3.1 mmol/L (56 mg/dL) at ${lowAt}`), 'the recent low is named in mmol/L with its ward-clock time', nurseText.slice(0, 400));
    check(lowDetail.glucose_unit_sent === 'mmol/L' && nurseText.includes('BG in mmol/L'), 'the page says the unit sent');
    check(nurseText.includes("Chart's next BG check") && nurseText.includes("Model's next BG check"), 'both next checks are labelled');
    check(nurseText.includes(lowDetail.protocol.action), "the chart's whole action is on the page", lowDetail.protocol.action);
    const jargon = ['LQG', 'risk-bounded', "paper's controller", 'gamma', 'sigma', 'beta', 'Gain'].filter((w) => nurseText.includes(w));
    check(jargon.length === 0, 'no model jargon on the nurse\'s part of the page', jargon);
    await page.screenshot({ path: path.join(ROOT, 'docs/ui/recent-low-mmol-1440.png') });

    // Records that lie and readings too old to act on: the first words a nurse reads.
    const firstWarning = async () => page.$eval('ul.guards[aria-label=Warnings] li span', (e) => e.textContent.trim());
    await page.goto(`${BASE}/ui/recommendations/${slipId}`);
    const slipDetail = (await api('GET', `/v1/recommendations/${slipId}`, 'clinician')).json;
    await compareNumbers(page, slipDetail, 'a drip charted at 40 U/h');
    const slipFirst = await firstWarning();
    check(slipFirst.startsWith('Check the pump: the charted rate is 40 U/h'), 'a decimal slip on the pump is the first warning on the page', slipFirst);
    check(!slipDetail.protocol.action.includes('40.0 U/h'), 'the chart does not keep the insulin at the slipped rate', slipDetail.protocol.action);
    check(slipDetail.lqg.status !== 'available' || slipDetail.lqg.rate_u_per_h <= 4.0, "the model gives at most the window's highest believable rate", slipDetail.lqg.rate_u_per_h);
    await page.goto(`${BASE}/ui/recommendations/${staleId}`);
    const staleDetail = (await api('GET', `/v1/recommendations/${staleId}`, 'clinician')).json;
    await compareNumbers(page, staleDetail, 'a reading 5 h old');
    const staleFirst = await firstWarning();
    check(staleFirst.startsWith('Measure BG now: the last reading is 5 h'), 'a stale reading is the first warning on the page', staleFirst);
    const staleAction = await page.$eval('[data-text="protocol.action"]', (e) => e.textContent.trim());
    check(staleAction.startsWith('Measure BG now'), "the chart's action begins with measuring BG", staleAction);
    check(staleDetail.next_check_at === staleDetail.decision_time, 'the next check of a stale reading is now', [staleDetail.next_check_at, staleDetail.decision_time]);
    await page.goto(`${BASE}/ui/recommendations/${low41Id}`);
    const low41Detail = (await api('GET', `/v1/recommendations/${low41Id}`, 'clinician')).json;
    await compareNumbers(page, low41Detail, 'a BG of 41');
    const low41Text = await page.$eval('main', (m) => m.textContent.replace(/\s+/g, ' '));
    check(!low41Text.includes('Chance of BG above') && !low41Text.includes('would need'), 'after a BG of 41 the page says nothing of a high or the insulin it would need');
    check(low41Detail.protocol.dextrose_g === 25, 'a BG of 41 gets 25 g of D50', low41Detail.protocol.dextrose_g);

    // Feedback through the form, found in the audit log.
    await page.goto(`${BASE}/ui/recommendations/${typicalId}`);
    await page.click('input[name=choice][value=accept_lqg]');
    await Promise.all([page.waitForNavigation(), page.click('form.stack button[type=submit]')]);
    const history = await page.$eval('#feedback-history', (t) => t.textContent);
    check(history.includes("accepted: model's rate") && history.includes('RN Test Nurse'), 'the feedback shows on the page with the person', history);
    const after = (await api('GET', `/v1/recommendations/${typicalId}`, 'auditor')).json;
    const fb = after.feedback[0] || {};
    check(after.feedback.length === 1 && fb.outcome === 'accepted' && fb.arm === 'lqg' && fb.user === 'RN Test Nurse', 'the feedback is in the audit log', after.feedback);
    const withFeedback = await compareNumbers(page, after, 'with its feedback');
    check(withFeedback.includes('feedback.0.audit.sequence'), "the feedback's sequence number is on the page");
    const verify = (await api('GET', '/v1/audit/verify', 'auditor')).json;
    check(verify.ok === true && verify.records === 10, 'the chain verifies with the feedback in it', verify);

    // A patient id holding markup is text.
    for (const url of [`${BASE}/ui/patients/${encodeURIComponent(HOSTILE)}`, `${BASE}/ui/recommendations/${hostileId}`]) {
      await page.goto(url);
      const shown = await page.$eval('#patient-id', (e) => e.textContent);
      const scripts = await page.$$eval('script, img', (els) => els.length);
      check(shown === HOSTILE && scripts === 0, `the hostile patient id renders as text (${url.includes('patients') ? 'list' : 'recommendation'})`, { shown, scripts });
    }
    check(dialogs.length === 0, 'no script ran', dialogs);

    // axe over every page a clinician sees.
    const ax = await ctx.newPage();
    for (const [url, label] of [
      [`${BASE}/ui`, 'the start page'], [`${BASE}/ui/patients/bed-12`, "the patient's list"],
      [`${BASE}/ui/recommendations/${typicalId}`, 'a recommendation'], [`${BASE}/ui/recommendations/${unavailableId}`, 'an unavailable advice'],
      [`${BASE}/ui/recommendations/${recentLowId}`, 'a recent low in mmol/L'],
      [`${BASE}/ui/recommendations/${slipId}`, 'a questioned pump rate'], [`${BASE}/ui/recommendations/${staleId}`, 'a stale reading'],
      [`${BASE}/ui/recommendations/00000000-0000-4000-8000-000000000000`, 'the not-found page'],
    ]) await axe(ax, url, label);
    await ax.close();

    // Logout ends the session.
    await page.goto(`${BASE}/ui`);
    await Promise.all([page.waitForNavigation(), page.click('header form button')]);
    check(page.url() === `${BASE}/ui/login`, 'logout goes to the login page');
    const gone = await page.goto(`${BASE}/ui/recommendations/${typicalId}`);
    check(gone.status() === 401 && !(await page.content()).includes('bed-12'), 'after logout the pages are closed', gone.status());
    await ctx.close();

    // The auditor.
    const actx = await browser.createBrowserContext();
    const ap = await actx.newPage();
    await ap.setViewport({ width: 1440, height: 900 });
    await axe(ap, `${BASE}/ui/login`, 'the login page');
    await ap.setBypassCSP(false);
    const apage = await actx.newPage();
    await apage.setViewport({ width: 1440, height: 900 });
    await login(apage, 'auditor');
    await apage.goto(`${BASE}/ui/audit`);
    await Promise.all([apage.waitForNavigation(), apage.click('#verify-button')]);
    const verified = await apage.$eval('#verify-result', (e) => e.textContent);
    check(verified.includes('Verified: all 10 records hold'), 'the audit page verifies the chain', verified);
    await apage.goto(`${BASE}/ui/audit`);
    const accepted = await apage.$eval('#counts tr[data-protocol=A] td[data-count=accepted]', (e) => e.textContent.trim());
    check(accepted === '1', 'the counts show the one accepted advice', accepted);
    await apage.screenshot({ path: path.join(ROOT, 'docs/ui/audit-1440.png') });
    await apage.select('#f-outcome', 'accepted');
    await Promise.all([apage.waitForNavigation(), apage.click('form.filters button')]);
    const filtered = await apage.$$eval('main table:not(#counts) tbody tr', (trs) => trs.length);
    check(filtered === 1, 'the outcome filter leaves the accepted one', filtered);
    const href = await apage.$eval('#csv-link', (a) => a.href);
    const cookies = (await apage.cookies()).map((c) => `${c.name}=${c.value}`).join('; ');
    const csv = await (await fetch(href, { headers: { cookie: cookies } })).text();
    const lines = csv.trim().split('\n');
    check(lines[0].startsWith('sequence,recommendation_id') && lines.length === 2 && lines[1].includes(typicalId), 'the CSV holds the filtered list', lines);
    await apage.goto(`${BASE}/ui/access`);
    const access = await apage.$eval('main table', (t) => t.textContent);
    check(access.includes('RN Test Nurse') && access.includes('view_recommendation') && access.includes('export_csv'), 'the access log shows who saw what');
    for (const [url, label] of [[`${BASE}/ui/audit`, 'the audit page'], [`${BASE}/ui/audit/verify`, 'the chain check'], [`${BASE}/ui/access`, 'the access log']]) await axe(ap, url, label);
    await actx.close();
  } finally {
    await browser.close();
  }
  console.log(failures === 0 ? 'browser: all checks passed' : `browser: ${failures} check(s) failed`);
  process.exit(failures === 0 ? 0 : 1);
})().catch((e) => { console.error(e); process.exit(1); });
