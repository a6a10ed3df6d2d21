openapi: 3.1.0
info:
  title: glycemic-cds
  version: 0.1.0
  summary: ICU glucose management decision support — MSG model and capped LQG advice beside the flow-chart protocol.
  description: |
    Post a patient's last 24 h of blood glucose (BG), IV insulin and tube-feed records; get the
    flow-chart protocol's advice, the capped LQG controller's advice (or why it is unavailable),
    the fitted model, forecasts under both rates, and every guard that fired. Every
    recommendation and every feedback is an append-only, hash-chained audit record, committed
    before the answer is sent.

    Every error is `application/problem+json` (RFC 9457) with a stable `code`; invalid input
    names each offending field by JSON pointer in `errors`. A refused request changes nothing.

    Authentication: `Authorization: Bearer <API key>`. Roles: `integration` posts windows;
    `clinician` reads and gives feedback; `auditor` reads and verifies. A fresh install creates
    one key per role on first start and prints them once.

    Numbers are rounded once, to a precision that means something clinically, and the response
    and the audit record carry the same values: glucose (mg/dL) to 0.1, rates (U/h), boluses and
    dextrose to 0.01, the gain to 1e-5, hours to 0.001, the fitted parameters to 5 significant
    digits, the negative log-likelihood to 0.001.

    Paths with a trailing slash are served as without it.

    Changes since 0.1.0 of this document (the JSON fields of a recommendation are unchanged):
    new unavailable reason `insulin_effect_not_identified`; new warnings `parameter_at_bound`
    and `decision_time_in_past`; new refusals `likely_mmol_per_l`, `likely_mg_per_dl` and
    `decision_time_in_future` (422); 401s carry `missing_authorization`,
    `malformed_authorization` or `unknown_key` instead of `unauthorized`; feedback gains `arm`
    and `corrects` (a second feedback without `corrects` is 409 `feedback_exists`), and an
    acceptance must name the advice it accepts; the last page's `next_cursor` is null; a 201
    carries `Location`.

    Engine msg-lqg 3 (the risk-bounded controller, the default; `--controller paper` restores
    the paper's): `lqg` gains the optional fields `controller`, `paper_rate_u_per_h`,
    `next_check_at` and `risk`; a guard may carry `value_u_per_h` and `binding`; new guard codes
    `hypoglycaemia_risk_cap`, `equilibrium_cap`, `step_limit`, `hyperglycaemia_floor`,
    `risk_at_zero_insulin`; new warning `bg_fell_faster_than_model`. Under the risk-bounded
    controller `lqg.rate_u_per_h` is its own rate and `lqg.target_mg_dl` the middle of the
    target range. No field was removed or renamed; records stored before keep their shape.

    FHIR R4 input: `POST /v1/recommendations` also takes a Bundle as `application/fhir+json`
    (query parameters `decision_time` and `protocol`); window records gain the optional
    `source`.

    Engine msg-lqg 4 (real EHR traffic): the fitted parameters are given to 5 significant digits
    (were fixed decimals), so that the recorded negative log-likelihood is reproduced from them;
    new unavailable reason `too_little_data` (under 12 h between the first and last BG, or
    fewer than 6 values: the chart's advice stands); new warnings `short_window` (12-20 h of
    data), `failed_readings_skipped` and `fhir_server_message` (FHIR input); new optional fields
    `glucose_span_h` and `order` (CDS order-sign); the window takes `dextrose` records; a FHIR
    post takes an optional `patient_id`, and then, as every CDS call does, refuses any resource
    of another patient (422 `patient_mismatch`, naming the resource). Guard texts give their
    limits in numbers. Nothing was removed or renamed.

    Engine msg-lqg 5 (calibrated risk, `spec/risk-aware.md` Revision 2): the risk figures, the
    chance constraint and the next check average the forecast over insulin sensitivity with a
    spread learned from data by `glycemic-cds calibrate` (omega, the drift per sqrt(hour), and
    kappa, the share of the fit's variance of ln beta a forecast shows) and loaded with
    `--risk-settings`; the shipped settings are in `docs/calibration/`. The same fields, with
    figures that now match observed frequencies far more closely (the README measures how
    closely). Every audit record holds the settings in force with their provenance (source,
    pairs, patients, date, engine) under `settings.risk_settings_provenance`. No field of this
    API was added, removed or renamed.

    The ward's prior (`--prior FILE`, written by `glycemic-cds prior`): one optional field is
    added, `model.prior`, present only when the service runs with a prior; without one nothing
    changes. With it, `too_little_data` applies under 4 h or 3 BG values (instead of 12 h or 6)
    and `short_window` says how much the prior carried. Every audit record made with a prior
    holds its provenance under `settings.prior_provenance`.

    The shipped population prior (`spec/risk-aware.md` Revision 3, R9): without `--prior`, the
    risk-bounded controller's fit is now maximum a posteriori under a population prior built into
    the service (`priors/population.json`, learned from the project's synthetic ward and widened
    so that a day of the patient's own data dominates). So `model.prior` is now present by
    default, with the prior's (usually small) share; `too_little_data` still applies under 12 h
    or 6 BG values with it (only a ward's own prior advises shorter windows), and every audit
    record names it under `settings.prior_provenance` (`covariance_widened_by: 4`). `--prior
    none` gives the paper's maximum-likelihood fit, as before, and so does `--controller paper`.
    No field was added, removed or renamed.

    The whole fit's spread (`spec/risk-aware.md` Revision 3, R8; the default since engine
    msg-lqg 8): the figures, the chance constraint and the next check carry the uncertainty of
    all four fitted parameters rather than of insulin sensitivity alone (the nested posterior,
    `"spread": "whole_fit_nested"` in the settings; with `covariance_scale`, kappa of the whole
    fit, default 1). So one optional field, `lqg.risk.lqg_beta_only`, is now present by default
    under the risk-bounded controller: the advised rate's figures with Revision 2's spread, for
    comparison, never used for a decision. The figures themselves keep their names and meaning;
    their values change (in stable windows the chance of a low at the rate in force falls to
    near zero). A settings file with `"spread": "beta_only"` gives Revision 2's figures and no
    `lqg_beta_only`. The settings in every audit record carry `spread` and `covariance_scale`. A settings file may also set `"hold_in_range": true` (measured,
    off by default): a patient inside the target whose forecast under the rate in force stays
    there until the check keeps that rate; the record's settings then carry `hold_in_range`
    (absent when false, so records under the shipped settings are unchanged).

    Engine msg-lqg 9: a patient steady for the last 6 h (no new insulin rate or feed, recorded
    or planned; no bolus, subcutaneous dose or dextrose; at least 3 readings spanning 4 h, the
    last at most 2 h old, all inside the target and within 25 mg/dL of each other) whose BG and
    forecast under the rate in force stay inside the target until the check keeps the rate in
    force under the risk-bounded controller, not after a surprise fall or while the latest
    reading is to be confirmed, the bounds still applying (`hold_when_steady`, on by default;
    a settings file without the field, as every one written before msg-lqg 9, loads with it on).
    New warning `rate_held_steady` says so when the rate given is the rate in force. The
    settings in every audit record gain `hold_when_steady`. `calibrate` under the whole fit's spread now
    learns omega and `covariance_scale` (on a grid, by the predictive log-likelihood of the
    whole fit's forecast) where it kept them before. No response field was removed or renamed.

    Engine msg-lqg 10 (the second clinical review, `docs/design/clinical-rules.md`). New
    warnings, the first a nurse reads: `confirm_insulin_rate`, `confirm_nutrition_rate` and
    `confirm_dextrose_rate` (a charted rate that cannot be right: an insulin rate above the
    25 U/h cap, or more than 3 times the window's highest other rate and above 10 U/h; a feed
    above 250 mL/h; dextrose above 50 g/h; the record is left out of every input, the card is
    `critical` and opens "Check the pump"), `stale_glucose` (the latest BG is older than the
    chart's longest wait for a check plus 1 h, 3 h for the shipped charts: both advices' next
    check is now, the chart never raises the rate on it, the model is unavailable with reason
    `stale_glucose`, and the card opens "Measure BG now"), `high_need` (BG at or above 250 mg/dL
    at the last two checks and not falling: the chart's rate is the model's floor) and
    `persistent_hyperglycaemia` (at or above 300 mg/dL at three checks or for 4 h: "call the
    physician"), `carbohydrate_stopped` (a feed, parenteral nutrition or a dextrose infusion
    of 5 g/h or more stopped in the last 2 h or planned within the hour: the model halves the
    rate in force, or keeps at most it with BG at or above 200 and rising, and checks within
    1 h), `insulin_interrupted` (a drip off for 30 min or more with no reading below 100 mg/dL
    from 6 h before the stop: the chart resumes the rate before the stop and applies its rules
    for the current BG; the model restarts at most one step above it) and
    `simultaneous_records` (insulin or nutrition records at one time with different values: the
    last in the list is taken; such windows were refused with `duplicate_time` before). New
    guard codes `high_need_floor`, `implausible_record`, `carbohydrate_stopped` and
    `interruption_restart`. The rate of change the falling-BG rule reads is a least-squares
    slope over the readings of the last 90 min when they span 30 min or more (else the latest
    against the last reading 30 min to 3 h before it), so one reading's dip among 15-min
    readings is not a fall. Above the cap the chart's `protocol.action` opens with "Call the
    physician before going above 25 U/h. The chart asks ..."; `protocol.next_check_at` may be
    the decision time (a stale reading). Within 1 h of a low or dextrose the non-binding
    `hyperglycaemia_floor` guard is not reported, and a dextrose bolus given now raises the
    forecast and the risk figures by at most 4 mg/dL a gram (25 g: 100 mg/dL). Under the
    risk-bounded controller the fit follows a rise of basal glucose within the window (warning
    `basal_glucose_rose`, `model.basal_change`). On a window sent in mmol/L, `protocol.rule`
    reads in mmol/L with mg/dL beside. Within 1 h of a low or dextrose `lqg.risk.after_low` is
    true and the pages leave out the chance of BG above 250. No response field was removed or
    renamed.

    A ward's recalibration (`spec/risk-aware.md` R11): a settings file that `calibrate` wrote
    may carry `recalibration` (`below_70` and/or `below_80`, each a logistic map on the
    figure's logit with its covariance and the pairs it was learned on). The shown
    `p_below_70_before_next_check`, `p_below_80_before_next_check` and their `_at_next_check`
    figures are then the model's through that map, at its upper 90% band, and the chance constraint and the next check hold the shown
    figure, not the model's, to `alpha`. A map that `calibrate` writes has a slope of at most 1,
    held at 1 when it was learned from fewer than 20 readings below its threshold; a file
    written before, with a steeper slope, still loads and is applied as written. No response field was added, removed or renamed; the
    settings in every audit record gain `recalibration` only when one is in force.

    Engine msg-lqg 6 (clinical safety, `spec/clinical-safety.md`): the model's rate is held in an
    ordered list of clinical rules, each a new guard code: `falling_bg` (a falling BG never
    gets more insulin; a fast fall a 30 min hold), `recent_low` (after a BG below 70 mg/dL no
    insulin from the model until BG is back, then at most the chart's restart for 4 h),
    `nutrition_reduced` (a cut in nutrition, done or planned, never raises the rate),
    `chart_safety_action` (while the chart stops or holds the drip, gives dextrose or calls the
    physician, at most the chart's rate) and `confirm_latest_reading` (a latest reading that
    jumped is repeated first; at most the rate in force and a check within 15 min). The
    envelope may bring `lqg.next_check_at` forward. New optional fields: `protocol.action` (the
    chart's whole action in words with its numbers), `glucose_unit_sent` (the unit the card and
    pages show BG in; every number here stays mg/dL) and `excluded_readings` (readings left out
    of the fit, warning `reading_excluded`). New warnings `confirm_latest_reading`,
    `reading_excluded`, `duplicate_readings_merged`, `simultaneous_readings_averaged` and
    `chart_ignores_nutrition_cut` (the chart raises the rate after a nutrition cut): readings
    at one minute no longer refuse the window (the `duplicate_time` refusal remains for two
    different rates at one time). `parameter_at_bound` is a top-level warning only for the
    insulin effect; other bounds stay in `model.warnings`. New unavailable reason
    `subcutaneous_insulin_active`. The window takes `insulin_boluses`, `subcutaneous_insulin`,
    `conditions` (`dka`, `hhs`: refused with 422 `unsupported_condition`, since neither advice is
    for them) and, on nutrition, `planned` (a change up to 2 h ahead; beyond, 422
    `planned_too_far_ahead`) and `route`. The chart calls the physician for the rate it advises
    as well as the rate in force, and always above 25 U/h. Guard and warning texts are worded
    for a nurse, in the unit sent and on the ward's clock; the risk figures of each advice are at
    its own next check (`lqg.risk.protocol` at `protocol.next_check_at`). Nothing was removed
    or renamed.

    Research software: not validated clinically.
  license:
    name: MIT OR Apache-2.0
servers:
  - url: http://127.0.0.1:8080
security:
  - bearerAuth: []
tags:
  - name: recommendations
  - name: audit
  - name: protocols
  - name: operations
  - name: cds-hooks

paths:
  /v1/recommendations:
    post:
      tags: [recommendations]
      operationId: createRecommendation
      summary: Fit the model, advise, audit, and return the recommendation.
      description: |
        Role `integration`. The recommendation is stored in the audit log before the 201 is
        sent. With an `Idempotency-Key`, the same key and body return the first answer (one
        audit record); the same key with a different body is 409.

        `decision_time` is checked against the service's clock: more than 5 min ahead is refused
        (422 `decision_time_in_future`); more than 1 h behind gives the warning
        `decision_time_in_past`. Glucose labelled mg/dL that reads like mmol/L (a whole window
        of 1-40, or a value of 1-10 beside mg/dL values) is refused with `likely_mmol_per_l`;
        the reverse with `likely_mg_per_dl`.

        **FHIR R4 input.** With `Content-Type: application/fhir+json` the body is a FHIR R4
        Bundle (`searchset`, `collection` or `batch-response`) of the patient's glucose and
        weight `Observation`s, insulin `MedicationAdministration`s and `NutritionOrder`s, and
        `decision_time` and `protocol` are query parameters (required then, refused otherwise).
        The Bundle is read into the native window (`spec/interop.md`: LOINC glucose codes, UCUM
        units from `valueQuantity.code`, statuses, `rateQuantity` or `rateRatio` in U/h, [IU]/h,
        units/hr, or mL/h with the Medication's strength); each record keeps its `source`
        (resource and code) in the stored window. A Bundle that cannot be read is a 422
        `invalid_window` whose `errors` point into the Bundle (`/entry/3/resource/valueQuantity/code`)
        and name the resource (`Observation/bg-3`). Feeds read from NutritionOrder add the warning
        `feeds_as_ordered`; a formula missing from the formula table (`--formulas`) adds
        `formula_carbs_assumed`. Entries that are not data are skipped: search outcomes
        (`search.mode: outcome`) and informational OperationOutcomes (their text in the warning
        `fhir_server_message`); an OperationOutcome with an error is a refusal. Failed readings
        (no value with a `dataAbsentReason`, or `cancelled`) are skipped and counted in
        `failed_readings_skipped`. Dextrose `MedicationAdministration`s (RxNorm 4850, SNOMED
        387319002, or a text naming dextrose or glucose with a strength such as D50 or 10%) become
        the window's `dextrose` records, in grams.
      parameters:
        - $ref: '#/components/parameters/IdempotencyKey'
        - name: decision_time
          in: query
          required: false
          description: FHIR input only (then required). RFC 3339 with an offset.
          schema: { type: string }
        - name: protocol
          in: query
          required: false
          description: FHIR input only (then required). The chart's id.
          schema: { type: string }
        - name: patient_id
          in: query
          required: false
          description: |
            FHIR input only, optional: the patient the Bundle must be about. Every resource read must
            then name `Patient/{patient_id}`, else 422 with `patient_mismatch` naming the resource.
          schema: { type: string }
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: '#/components/schemas/PatientWindow' }
            examples:
              typical: { $ref: '#/components/examples/TypicalWindow' }
          application/fhir+json:
            schema:
              type: object
              description: A FHIR R4 Bundle; only the elements named above are read, others are ignored.
              required: [resourceType, type]
              properties:
                resourceType: { const: Bundle }
                type: { type: string, enum: [searchset, collection, batch-response] }
                entry:
                  type: array
                  items:
                    type: object
                    properties:
                      resource: { type: object }
      responses:
        '201':
          description: The recommendation, with its id and audit record.
          headers:
            x-request-id: { $ref: '#/components/headers/RequestId' }
            Location: { description: The recommendation's URL., schema: { type: string } }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Recommendation' }
        '400': { $ref: '#/components/responses/BadRequest' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '409': { $ref: '#/components/responses/Conflict' }
        '413': { $ref: '#/components/responses/PayloadTooLarge' }
        '415': { $ref: '#/components/responses/UnsupportedMediaType' }
        '422': { $ref: '#/components/responses/Unprocessable' }
        '503': { $ref: '#/components/responses/Unavailable' }
    get:
      tags: [recommendations]
      operationId: listRecommendations
      summary: Stored recommendations, newest first, with cursor paging.
      description: |
        Roles `clinician` and `auditor`. Unknown query parameters are refused, and so is a
        `patient_id` or `protocol` with a control character (400 `invalid_query`; no stored
        window has one). "Newest first" is the order the records were written in (descending
        sequence number), not decision time. A `+` in a time's offset may be sent as is or
        encoded as `%2B`. Each call is written to the access log (`GET /v1/access-log`) with
        its query, and its patient when it lists one.
      parameters:
        - { name: patient_id, in: query, required: false, schema: { type: string, minLength: 1, maxLength: 128 } }
        - { name: from, in: query, required: false, description: Decision time at or after this instant., schema: { type: string, format: date-time } }
        - { name: to, in: query, required: false, description: Decision time before this instant., schema: { type: string, format: date-time } }
        - { name: protocol, in: query, required: false, schema: { type: string, minLength: 1, maxLength: 32 } }
        - { name: limit, in: query, required: false, schema: { type: integer, minimum: 1, maximum: 100, default: 20 } }
        - { name: cursor, in: query, required: false, description: The `next_cursor` of the previous page., schema: { type: string, pattern: '^s[0-9]+$' } }
      responses:
        '200':
          description: One page.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/RecommendationList' }
        '400': { $ref: '#/components/responses/BadRequest' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /v1/recommendations/{id}:
    get:
      tags: [recommendations]
      operationId: getRecommendation
      summary: A stored recommendation with its full input window and its feedback.
      description: Roles `clinician` and `auditor`. Each read is written to the access log (`GET /v1/access-log`) with the record and its patient.
      parameters:
        - $ref: '#/components/parameters/RecommendationId'
      responses:
        '200':
          description: The stored recommendation.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/StoredRecommendation' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '404': { $ref: '#/components/responses/NotFound' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /v1/recommendations/{id}/feedback:
    post:
      tags: [recommendations]
      operationId: createFeedback
      summary: Record whether the advice was accepted or overridden.
      description: |
        Role `clinician`. Appended to the audit log before the 201 is sent. An acceptance names
        the advice accepted (`arm`) or gives its rate (which must match one advice); an
        override gives the rate set and why. One feedback is current at a time: a later one
        must name the current one in `corrects` (else 409 `feedback_exists`, whose detail names
        it), and the history shows each corrected feedback's `superseded_by`.
      parameters:
        - $ref: '#/components/parameters/RecommendationId'
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: '#/components/schemas/FeedbackRequest' }
            examples:
              overridden:
                value: { outcome: overridden, rate_given_u_per_h: 3.0, reason: "patient going to theatre; feeds stopped" }
              accepted:
                value: { outcome: accepted, arm: lqg }
      responses:
        '201':
          description: The feedback record.
          headers:
            Location: { description: The recommendation's URL (which shows the feedback)., schema: { type: string } }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Feedback' }
        '400': { $ref: '#/components/responses/BadRequest' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '404': { $ref: '#/components/responses/NotFound' }
        '409': { $ref: '#/components/responses/FeedbackConflict' }
        '413': { $ref: '#/components/responses/PayloadTooLarge' }
        '415': { $ref: '#/components/responses/UnsupportedMediaType' }
        '422': { $ref: '#/components/responses/Unprocessable' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /v1/recommendations/{id}/chart.svg:
    get:
      tags: [recommendations]
      operationId: getRecommendationChart
      summary: The picture of a stored recommendation (SVG).
      description: |
        Roles `clinician` and `auditor`, by API key only (the pages show the same picture inline;
        no `/v1` route accepts the pages' session cookie). Drawn from the stored record, never
        recomputed: BG over the 24 h window and the forecast horizon (the later next check plus
        2 h) with the measured values, the target range, lines at 70, 180 and 250 mg/dL, the
        forecast mean and its 5-95% band under the model's rate and under the protocol's; below,
        the insulin rate (U/h) and the feed rate (mL/h, right scale) with both advised rates from
        the decision on; the decision and next-check times marked. Times are local clock times
        of the decision's UTC offset, shown once on the axis. Each request is written to the
        access log.
      parameters:
        - $ref: '#/components/parameters/RecommendationId'
      responses:
        '200':
          description: The picture.
          content:
            image/svg+xml:
              schema: { type: string }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '404': { $ref: '#/components/responses/NotFound' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /v1/audit/verify:
    get:
      tags: [audit]
      operationId: verifyAudit
      summary: Verify the audit log's hash chain from the last verified head.
      description: |
        Role `auditor`. Incremental: the check starts from the head of the last verification
        that held (`verified_from` records), confirms that this record still has the hash it had
        then, and recomputes the chain over what was appended since, at most 100,000 records a
        call (`complete` is false when more remain: call again, or run a full verification with
        `POST /v1/audit/verify-jobs`). So it answers within the request timeout at any size; a
        change to a record verified earlier is found by a full verification. `ok` is false, with
        the first broken sequence number, when a record was edited, deleted or reordered, when a
        column that copies a field of a record for the queries (its patient, decision time,
        chart, the feedback's recommendation, outcome, kind, creation time, key, request and
        idempotency key) disagrees with the record (the reason names the column), and, when the
        service signs heads (`serve --signing-key`), when the log does not hold a signed head of
        its checkpoint file or ends before one. Each call is recorded and written to the access
        log.
      responses:
        '200':
          description: The result of the check.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Verification' }
              examples:
                intact: { value: { ok: true, records: 42, verified_from: 40, complete: true, head: "sha256:5f2c0d1e8a7b6c5d4e3f2a1b0c9d8e7f6a5b4c3d2e1f0a9b8c7d6e5f4a3b2c1d" } }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /v1/audit/verify-jobs:
    post:
      tags: [audit]
      operationId: startVerifyJob
      summary: Start a full verification of the audit log, from its first record.
      description: |
        Role `auditor`. Runs in the replica that answers, in the background, streaming the log in
        constant memory; while one runs, a second call answers that one. Read its progress and
        result at the `Location` (on the same replica: a job lives in its process, and ends with
        it). Written to the access log.
      responses:
        '202':
          description: The job, running.
          headers:
            Location: { description: The job's URL., schema: { type: string } }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/VerifyJob' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /v1/audit/verify-jobs/{id}:
    get:
      tags: [audit]
      operationId: getVerifyJob
      summary: A full verification's progress, and its result once done.
      description: Role `auditor`. The 16 newest jobs of the replica are kept.
      parameters:
        - { name: id, in: path, required: true, schema: { type: string } }
      responses:
        '200':
          description: The job.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/VerifyJob' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '404': { $ref: '#/components/responses/NotFound' }

  /v1/access-log:
    get:
      tags: [audit]
      operationId: listAccessLog
      summary: Who read what, and when, over the API and on the pages.
      description: |
        Role `auditor`. Newest first (by the line's sequence number), with cursor paging. Every
        read of patient data is a line: over the API a recommendation (`api_get_recommendation`),
        a list (`api_list_recommendations`, with its query), a picture (`view_chart`), a verify
        (`api_verify_chain`), a full verification started (`start_verify_job`), this log (`api_access_log`); on the pages each page view, export
        and login. `patient_id` is the patient whose data was read, absent when the line is about
        no one patient. Lines before this field existed have it only for a patient's page.
        Unknown query parameters are refused.
      parameters:
        - { name: key_id, in: query, required: false, description: The reader's key id (as `keys list` shows it)., schema: { type: string, minLength: 1, maxLength: 64 } }
        - { name: patient_id, in: query, required: false, schema: { type: string, minLength: 1, maxLength: 128 } }
        - { name: action, in: query, required: false, schema: { type: string, minLength: 1, maxLength: 64 } }
        - { name: from, in: query, required: false, description: Read at or after this instant., schema: { type: string, format: date-time } }
        - { name: to, in: query, required: false, description: Read before this instant., schema: { type: string, format: date-time } }
        - { name: limit, in: query, required: false, schema: { type: integer, minimum: 1, maximum: 100, default: 50 } }
        - { name: cursor, in: query, required: false, description: The `next_cursor` of the previous page., schema: { type: string, pattern: '^s[0-9]+$' } }
      responses:
        '200':
          description: One page.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/AccessLogPage' }
        '400': { $ref: '#/components/responses/BadRequest' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /v1/protocols:
    get:
      tags: [protocols]
      operationId: listProtocols
      summary: The loaded flow charts.
      description: Any role.
      responses:
        '200':
          description: The charts.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/ProtocolList' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }

  /v1/protocols/{id}:
    get:
      tags: [protocols]
      operationId: getProtocol
      summary: One chart with its rules in words.
      description: Any role.
      parameters:
        - { name: id, in: path, required: true, schema: { type: string, minLength: 1, maxLength: 32 }, example: A }
      responses:
        '200':
          description: The chart.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/ProtocolDetail' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '429': { $ref: '#/components/responses/TooManyRequests' }
        '408': { $ref: '#/components/responses/Timeout' }
        '404': { $ref: '#/components/responses/NotFound' }

  /healthz:
    get:
      tags: [operations]
      operationId: healthz
      summary: Liveness.
      security: []
      responses:
        '200':
          description: The process answers.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Health' }

  /readyz:
    get:
      tags: [operations]
      operationId: readyz
      summary: Readiness, including the database.
      security: []
      responses:
        '200':
          description: Ready.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/Health' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /metrics:
    get:
      tags: [operations]
      operationId: metrics
      summary: Prometheus metrics (OpenMetrics text).
      security: []
      responses:
        '200':
          description: Request counts and latencies (by method and route), refusals, recommendations by controller status, guards, warnings.
          content:
            application/openmetrics-text:
              schema: { type: string }

  /openapi.yaml:
    get:
      tags: [operations]
      operationId: openapi
      summary: This document.
      security: []
      responses:
        '200':
          description: The OpenAPI document.
          content:
            application/yaml:
              schema: { type: object, description: This OpenAPI document. }

  /cds-services:
    get:
      tags: [cds-hooks]
      operationId: cdsDiscovery
      summary: CDS Hooks 2.0.1 discovery.
      description: |
        The two services and their prefetch templates. Like every CDS call it needs a JWT from a
        configured CDS client (`--cds-clients`); without clients the CDS endpoints answer 404.
        A failed check is a 401 whose `code` names it: `jwt_missing`, `jwt_malformed`,
        `jwt_algorithm_not_allowed` (none, HMAC), `jwt_wrong_type`, `jwt_unknown_issuer`,
        `jwt_unknown_key`, `jwt_bad_signature`, `jwt_wrong_audience` (the exact URL called,
        from `--public-url`), `jwt_expired`, `jwt_iat_too_old` (over 5 min, 60 s leeway),
        `jwt_missing_claim`, `jwt_replayed` (a `jti` that this service, or any replica on the
        same database, already accepted within the token's life). Since the `jti` is claimed in
        the database, every CDS call, this one too, answers 503 while the database does not.
      security: [{ cdsJwt: [] }]
      responses:
        '200':
          description: The services.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/CdsDiscovery' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/NotFound' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /cds-services/{id}:
    post:
      tags: [cds-hooks]
      operationId: cdsCall
      summary: "Call a CDS service: `icu-insulin-advice` (patient-view) or `icu-insulin-order` (order-sign)."
      description: |
        The prefetch (`glucose`, `weight`, `insulin`, `feeds`; a key may be `null` for no data)
        is read as FHIR R4 (see `POST /v1/recommendations`), advised at the service's clock with
        the chart of `--cds-protocol`, audited like any recommendation (the request's
        `fhirAuthorization` is never stored), and answered as one card whose `uuid` is the
        recommendation's id. `hookInstance` is the idempotency key: the same call (ignoring
        `fhirAuthorization`) gives the first answer. order-sign adds a suggestion updating the
        draft MedicationRequest to the advised rate. A missing or failed prefetch key is fetched
        from `fhirServer` with `fhirAuthorization.access_token` (only a server on the client's
        `fhir_servers` list, over https); failing that, 412 `prefetch_unavailable` with the
        reason.
      security: [{ cdsJwt: [] }]
      parameters:
        - name: id
          in: path
          required: true
          schema: { type: string }
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: '#/components/schemas/CdsRequest' }
      responses:
        '200':
          description: The card.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/CdsResponse' }
        '400': { $ref: '#/components/responses/BadRequest' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/NotFound' }
        '409': { $ref: '#/components/responses/Conflict' }
        '412':
          description: A prefetch key is missing or failed, and could not be fetched.
          content:
            application/problem+json:
              schema: { $ref: '#/components/schemas/Problem' }
        '413': { $ref: '#/components/responses/PayloadTooLarge' }
        '422': { $ref: '#/components/responses/Unprocessable' }
        '503': { $ref: '#/components/responses/Unavailable' }

  /cds-services/{id}/feedback:
    post:
      tags: [cds-hooks]
      operationId: cdsFeedback
      summary: CDS Hooks feedback on a card (accepted or overridden).
      description: |
        Each item is appended to the audit history of the card's recommendation (its `uuid`),
        with `via: cds-hooks`, the `outcomeTimestamp` and the suggestions accepted. The same item
        again gives the feedback already stored; a different one corrects the current feedback.
        Answers the ids of the feedback records.
      security: [{ cdsJwt: [] }]
      parameters:
        - name: id
          in: path
          required: true
          schema: { type: string }
      requestBody:
        required: true
        content:
          application/json:
            schema:
              type: object
              required: [feedback]
              properties:
                feedback:
                  type: array
                  items:
                    type: object
                    required: [card, outcome, outcomeTimestamp]
                    properties:
                      card: { type: string, format: uuid }
                      outcome: { type: string, enum: [accepted, overridden] }
                      acceptedSuggestions: { type: array, items: { type: object, required: [id], properties: { id: { type: string } } } }
                      overrideReason: { type: object }
                      outcomeTimestamp: { type: string }
      responses:
        '200':
          description: The feedback records.
          content:
            application/json:
              schema:
                type: object
                required: [recorded]
                properties:
                  recorded: { type: array, items: { type: string, format: uuid } }
        '400': { $ref: '#/components/responses/BadRequest' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/NotFound' }
        '409': { $ref: '#/components/responses/FeedbackConflict' }
        '422': { $ref: '#/components/responses/Unprocessable' }
        '503': { $ref: '#/components/responses/Unavailable' }

components:
  securitySchemes:
    cdsJwt:
      type: http
      scheme: bearer
      bearerFormat: JWT
      description: A JWT signed by a configured CDS client (ES384, RS384, ES256 or RS256), `aud` the URL called.
    bearerAuth:
      type: http
      scheme: bearer
      description: An API key, `gcds_<16 hex id>_<48 hex secret>`. Only its SHA-256 is stored.

  headers:
    RequestId:
      description: The request id the service gave this request (also in its log line and audit record).
      schema: { type: string, format: uuid }

  parameters:
    IdempotencyKey:
      name: Idempotency-Key
      in: header
      required: false
      description: 1-255 visible ASCII characters, scoped to the calling key.
      schema: { type: string, minLength: 1, maxLength: 255, pattern: '^[!-~]+$' }
    RecommendationId:
      name: id
      in: path
      required: true
      schema: { type: string, format: uuid }

  responses:
    BadRequest:
      description: Malformed JSON, or an invalid header or query parameter.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    Unauthorized:
      description: |
        No `Authorization` header (`missing_authorization`), one that is not `Bearer <key>`
        (`malformed_authorization`; the scheme is case-insensitive), a key this service does
        not know (`unknown_key`), a key that was revoked (`key_revoked`; every replica refuses
        it within a second) or one past its expiry (`key_expired`).
      headers:
        WWW-Authenticate: { schema: { type: string } }
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    TooManyRequests:
      description: |
        The key sent more requests than `serve --rate-limit-per-minute` allows (`rate_limited`;
        off unless configured, counted per replica). `Retry-After` gives the seconds to wait.
      headers:
        Retry-After: { schema: { type: integer, minimum: 1 } }
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    Forbidden:
      description: The key's role may not do this.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    NotFound:
      description: No such resource.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    Conflict:
      description: The Idempotency-Key was used before with a different body.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    FeedbackConflict:
      description: Feedback exists and this one does not name it in `corrects` (`feedback_exists`).
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    PayloadTooLarge:
      description: The body is over the size limit.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    UnsupportedMediaType:
      description: The body is not application/json.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    Unprocessable:
      description: JSON, but invalid; `errors` names every offending field.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
          examples:
            unknownUnit:
              value:
                type: https://glycemic-cds.example/problems/invalid_window
                title: The patient window is invalid
                status: 422
                code: invalid_window
                detail: 'invalid window: 1 issue(s), first at /glucose/3/unit: unit "mg/dl" is not "mg/dL" or "mmol/L"'
                errors:
                  - { pointer: /glucose/3/unit, code: unknown_unit, message: 'unit "mg/dl" is not "mg/dL" or "mmol/L"' }
    Timeout:
      description: |
        The request took longer than the request timeout. A recommendation whose audit record was
        already committed stays stored; retry with the same Idempotency-Key to get its answer.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }
    Unavailable:
      description: The database is unavailable; nothing was stored.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/Problem' }

  examples:
    TypicalWindow:
      value:
        patient_id: opaque-123
        decision_time: '2026-03-02T14:00:00Z'
        protocol: A
        weight_kg: 82
        glucose:
          - { time: '2026-03-02T10:00:00Z', value: 158, unit: mg/dL }
          - { time: '2026-03-02T12:00:00Z', value: 161, unit: mg/dL }
          - { time: '2026-03-02T13:55:00Z', value: 187, unit: mg/dL }
        insulin:
          - { time: '2026-03-01T09:00:00Z', rate_u_per_h: 3.0 }
          - { time: '2026-03-02T09:00:00Z', rate_u_per_h: 3.5 }
        nutrition:
          - { time: '2026-03-01T20:00:00Z', rate_ml_per_h: 50, carbs_g_per_l: 140 }

  schemas:
    Instant:
      type: string
      format: date-time
      description: RFC 3339 with a UTC offset.

    PatientWindow:
      type: object
      additionalProperties: false
      required: [patient_id, decision_time, protocol]
      description: |
        Only records in the 24 h before `decision_time` are used; for insulin and nutrition the
        last record before the window gives the rate in force at its start. Records must be in
        time order and none after `decision_time` (a nutrition change marked `planned` may lie up
        to 2 h after it). Glucose readings less than a minute apart are one: identical ones merged
        (`duplicate_readings_merged`), different ones averaged (`simultaneous_readings_averaged`);
        of two or more different insulin or nutrition records at one time the last in the list is
        taken and the others named (`simultaneous_records`).
        Unknown fields are refused.
      properties:
        patient_id: { type: string, minLength: 1, maxLength: 128, description: Opaque; never logged. }
        decision_time: { $ref: '#/components/schemas/Instant' }
        protocol: { type: string, minLength: 1, maxLength: 32, description: 'A chart id: A, B, or one loaded from a file.' }
        weight_kg: { type: number, minimum: 20, maximum: 350, description: 70 kg assumed when absent (reported). }
        target_mg_dl:
          type: object
          additionalProperties: false
          required: [low, high]
          description: A patient-specific target; the LQG aims at `high`. The chart keeps its own.
          properties:
            low: { type: number, minimum: 70, maximum: 300 }
            high: { type: number, minimum: 70, maximum: 300 }
        glucose:
          type: array
          maxItems: 5000
          items:
            type: object
            additionalProperties: false
            required: [time, value, unit]
            properties:
              time: { $ref: '#/components/schemas/Instant' }
              value: { type: number, minimum: 0, description: 'In `unit`; 10-1500 mg/dL after conversion.' }
              unit: { type: string, enum: [mg/dL, mmol/L] }
              source: { $ref: '#/components/schemas/RecordSource' }
        insulin:
          type: array
          maxItems: 5000
          description: IV insulin rate changes; each rate holds until the next record.
          items:
            type: object
            additionalProperties: false
            required: [time, rate_u_per_h]
            properties:
              time: { $ref: '#/components/schemas/Instant' }
              rate_u_per_h: { type: number, minimum: 0, maximum: 100 }
              source: { $ref: '#/components/schemas/RecordSource' }
        nutrition:
          type: array
          maxItems: 5000
          description: Tube-feed rate changes; each rate holds until the next record.
          items:
            type: object
            additionalProperties: false
            required: [time, rate_ml_per_h]
            properties:
              time: { $ref: '#/components/schemas/Instant' }
              rate_ml_per_h: { type: number, minimum: 0, maximum: 500 }
              carbs_g_per_l: { type: number, minimum: 0, maximum: 500, description: 140 g/L assumed when absent (reported). }
              planned:
                type: boolean
                description: A planned change (a feed stop for a procedure), up to 2 h after `decision_time`; the forecasts and the `nutrition_reduced` rule see it (msg-lqg 6).
              route: { type: string, enum: [enteral, parenteral, dextrose], description: 'How nutrition is given; enteral when absent; shown on the page (msg-lqg 6).' }
              source: { $ref: '#/components/schemas/RecordSource' }
        insulin_boluses:
          type: array
          maxItems: 5000
          description: IV insulin boluses (msg-lqg 6); the model takes each as its units over one minute, beside the infusion. A bolus is never the rate in force.
          items:
            type: object
            additionalProperties: false
            required: [time, units]
            properties:
              time: { $ref: '#/components/schemas/Instant' }
              units: { type: number, exclusiveMinimum: 0, maximum: 50 }
              source: { $ref: '#/components/schemas/RecordSource' }
        subcutaneous_insulin:
          type: array
          maxItems: 5000
          description: |
            Subcutaneous insulin given (msg-lqg 6). While a dose acts (basal 24 h, intermediate and
            premixed 16 h, rapid 6 h) the model gives no rate (`subcutaneous_insulin_active`); the
            chart's advice stands.
          items:
            type: object
            additionalProperties: false
            required: [time, units, kind]
            properties:
              time: { $ref: '#/components/schemas/Instant' }
              units: { type: number, exclusiveMinimum: 0, maximum: 300 }
              kind: { type: string, enum: [basal, intermediate, rapid, premixed] }
              source: { $ref: '#/components/schemas/RecordSource' }
        conditions:
          type: array
          description: |
            Conditions the charts and the model are not written for (msg-lqg 6). A window naming one
            is refused with 422 `unsupported_condition` at `/conditions/N`, whose message names the
            ward protocol to use; a CDS call answers a critical card saying so.
          items: { type: string, enum: [dka, hhs] }
        dextrose:
          type: array
          maxItems: 5000
          description: |
            Dextrose given, as glucose input to the model (msg-lqg 4): a bolus (`time`, `grams`, e.g. 25 g
            for 50 mL of D50) or an infusion (`start`, `grams_per_h`, and `end` once stopped; e.g. 5 g/h
            for D10 at 50 mL/h). A bolus enters the model spread over one minute.
          items:
            type: object
            additionalProperties: false
            oneOf:
              - required: [time, grams]
              - required: [start, grams_per_h]
            properties:
              time: { $ref: '#/components/schemas/Instant' }
              grams: { type: number, exclusiveMinimum: 0, maximum: 100 }
              start: { $ref: '#/components/schemas/Instant' }
              end: { $ref: '#/components/schemas/Instant' }
              grams_per_h: { type: number, exclusiveMinimum: 0, maximum: 60 }
              source: { $ref: '#/components/schemas/RecordSource' }

    RecordSource:
      type: object
      additionalProperties: false
      required: [resource]
      description: Where a record came from (set when the window was read from a FHIR Bundle; optional otherwise).
      properties:
        resource: { type: string, description: "`ResourceType/id`, e.g. `Observation/bg-3`." }
        code: { type: string, description: "`system|code`, e.g. `http://loinc.org|41653-7` (glucose)." }

    TargetRange:
      type: object
      additionalProperties: false
      required: [low, high]
      properties:
        low: { type: number }
        high: { type: number }

    Coded:
      type: object
      additionalProperties: false
      required: [code, message]
      properties:
        code: { type: string }
        message: { type: string }

    Audit:
      type: object
      additionalProperties: false
      required: [sequence, hash]
      properties:
        sequence: { type: integer, minimum: 1 }
        hash: { type: string, pattern: '^sha256:[0-9a-f]{64}$' }

    Hold:
      oneOf:
        - type: object
          additionalProperties: false
          required: [kind]
          properties:
            kind: { const: stopped }
        - type: object
          additionalProperties: false
          required: [kind, minutes, then_rate_u_per_h, restart_at]
          properties:
            kind: { const: timed }
            minutes: { type: number }
            then_rate_u_per_h: { type: number, minimum: 0 }
            restart_at: { $ref: '#/components/schemas/Instant' }

    ProtocolAdvice:
      type: object
      additionalProperties: false
      required: [id, version, target_mg_dl, rate_u_per_h, bolus_u, next_check_at, hold, dextrose_g, rule, call_physician, change_mg_dl_per_h]
      properties:
        id: { type: string }
        version: { type: string }
        target_mg_dl: { $ref: '#/components/schemas/TargetRange' }
        rate_u_per_h: { type: number, minimum: 0 }
        bolus_u: { type: [number, 'null'], minimum: 0 }
        next_check_at: { $ref: '#/components/schemas/Instant' }
        hold:
          oneOf:
            - { type: 'null' }
            - { $ref: '#/components/schemas/Hold' }
        dextrose_g: { type: [number, 'null'], description: Grams of D50. }
        rule: { type: string, description: "The rule that fired, in words: the chart's own text for a window sent in mg/dL; for one sent in mmol/L each BG and change of BG it names is given in mmol/L with mg/dL beside (engine msg-lqg 10), and a formula of BG is said to take mg/dL." }
        action:
          type: string
          description: |
            The chart's whole action in words with its numbers, as the card and the page say it:
            "Stop the insulin. Give 12.5 g D50 (25 mL) now. Recheck BG in 15 min." (msg-lqg 6;
            absent in older records).
        call_physician: { type: boolean, description: "For the rate in force or the rate advised (msg-lqg 6), and always above 25 U/h." }
        change_mg_dl_per_h: { type: number }

    Guard:
      type: object
      additionalProperties: false
      required: [code, message]
      properties:
        code:
          type: string
          description: |
            `capped_at_max_rate`, `clipped_at_zero`, `hypoglycaemia_guard`, `dextrose_from_protocol`,
            under the risk-bounded controller `hypoglycaemia_risk_cap` (u_max), `equilibrium_cap`
            (u_eq), `step_limit` (previous rate + 3 U/h), `hyperglycaemia_floor` (u_hi) and
            `risk_at_zero_insulin` (even 0 U/h risks a low: 0 U/h and a check in 15 min), and under
            every controller the clinical rules (msg-lqg 6): `falling_bg`, `recent_low`,
            `nutrition_reduced`, `chart_safety_action`, `confirm_latest_reading`. For those,
            `value_u_per_h` is the most the rule lets the model give.
        message: { type: string }
        value_u_per_h: { type: number, description: "The bound's value (U/h), for the guards that have one." }
        binding: { type: boolean, description: "Present and true on the bound that set the rate." }

    RiskOfRate:
      type: object
      additionalProperties: false
      required: [p_below_70_before_next_check, p_below_80_before_next_check, p_above_250_at_next_check]
      properties:
        p_below_70_before_next_check:
          type: number
          minimum: 0
          maximum: 1
          description: |
            Largest chance of BG below 70 mg/dL at any 15-minute point from the decision to
            `lqg.next_check_at` plus the late margin (30 min), from the forecast with the uncertainty
            of insulin sensitivity (Gauss-Hermite over ln beta, 20 nodes), or, with the risk
            setting `"spread": "whole_fit"`, with the uncertainty of all four fitted parameters
            (their posterior from the fit's observed information; importance sampling, checked
            against Monte Carlo). Pointwise, not a first-passage probability. Includes the chart's
            dextrose when given.
        p_below_80_before_next_check: { type: number, minimum: 0, maximum: 1, description: The same below 80 mg/dL. }
        p_above_250_at_next_check: { type: number, minimum: 0, maximum: 1, description: "Chance of BG above 250 mg/dL at `lqg.next_check_at`." }
        p_below_70_at_next_check:
          type: number
          minimum: 0
          maximum: 1
          description: |
            Chance of BG below 70 mg/dL at `lqg.next_check_at` itself: what the reading then can confirm
            (msg-lqg 4; absent in older records). Pages and cards show these at-check figures.
        p_below_80_at_next_check: { type: number, minimum: 0, maximum: 1, description: The same below 80 mg/dL (msg-lqg 4). }

    Lqg:
      oneOf:
        - type: object
          additionalProperties: false
          required: [status, rate_u_per_h, raw_rate_u_per_h, capped, target_mg_dl, state_estimate_mg_dl, state_sd_mg_dl,
                     steady_state_rate_u_per_h, gain, hold_interval_h, dextrose_g, guards]
          properties:
            status: { const: available }
            controller:
              type: string
              enum: [paper, risk-bounded]
              description: The configured controller (new in engine msg-lqg 3; absent in older stored records).
            rate_u_per_h:
              type: number
              minimum: 0
              maximum: 25
              description: |
                The configured controller's rate: clipped to [0, 25] U/h, rounded to 0.1 (down, under the
                risk-bounded controller), guarded.
            paper_rate_u_per_h: { type: number, minimum: 0, maximum: 25, description: "The paper controller's capped, rounded rate, whichever controller advises (msg-lqg 3)." }
            next_check_at:
              allOf: [{ $ref: '#/components/schemas/Instant' }]
              description: |
                When to measure BG next under this advice: the chart's next check, or earlier when the
                risk-bounded controller's forecast asks for it (15, 30, 60 or 120 min; at most 60 min after
                `bg_fell_faster_than_model`). msg-lqg 3.
            raw_rate_u_per_h: { type: number, description: "The controller's rate before clipping and rounding (after the risk bounds)." }
            capped: { type: boolean }
            target_mg_dl: { type: number, description: "The aim: the top of the target range (paper), its middle (risk-bounded)." }
            state_estimate_mg_dl: { type: number }
            state_sd_mg_dl: { type: number, minimum: 0 }
            steady_state_rate_u_per_h: { type: number }
            gain: { type: number, description: (U/h) per mg/dL. }
            hold_interval_h: { type: number, exclusiveMinimum: 0 }
            dextrose_g: { type: [number, 'null'] }
            guards:
              type: array
              items: { $ref: '#/components/schemas/Guard' }
            risk:
              type: object
              additionalProperties: false
              required: [lqg, protocol]
              description: The risk of the advised rate up to `lqg.next_check_at`, and of the chart's rate (and hold) up to `protocol.next_check_at` (each at its own check since msg-lqg 6; both at `lqg.next_check_at` before).
              properties:
                lqg: { $ref: '#/components/schemas/RiskOfRate' }
                protocol: { $ref: '#/components/schemas/RiskOfRate' }
                lqg_beta_only:
                  $ref: '#/components/schemas/RiskOfRate'
                  description: |
                    Present when the risk settings carry the whole fit's spread (the default since
                    engine msg-lqg 8; absent under `"spread": "beta_only"`): the advised rate's
                    figures with the uncertainty of insulin sensitivity alone, as every figure was
                    before, for comparison. Never used for a decision.
                after_low:
                  type: boolean
                  description: |
                    Present and true within 1 h of a reading below the chart's low or of dextrose
                    (clinical rules, engine msg-lqg 10): the chances of BG above 250 mg/dL are kept
                    here for the record, and the pages do not show them, so that no figure speaks
                    of insulin while a low is treated. Absent otherwise.
        - type: object
          additionalProperties: false
          required: [status, reason, message]
          properties:
            status: { const: unavailable }
            controller: { type: string, enum: [paper, risk-bounded], description: The configured controller (msg-lqg 3). }
            reason: { type: string, enum: [subcutaneous_insulin_active, no_insulin_in_window, too_few_glucose_values, too_little_data, stale_glucose, fit_not_converged, insulin_effect_not_identified] }
            message: { type: string }

    Model:
      type: object
      additionalProperties: false
      required: [name, params, neg_log_likelihood, bg_values_used, converged, warnings]
      properties:
        name: { const: MSG }
        params:
          type: object
          additionalProperties: false
          required: [basal_glucose_mg_dl, gamma_per_h, sigma_mg_dl, beta_mg_dl_per_u]
          properties:
            basal_glucose_mg_dl: { type: number }
            gamma_per_h: { type: number }
            sigma_mg_dl: { type: number }
            beta_mg_dl_per_u: { type: number }
        neg_log_likelihood: { type: number }
        bg_values_used: { type: integer, minimum: 0 }
        converged: { type: boolean }
        warnings:
          type: array
          items: { $ref: '#/components/schemas/Coded' }
        prior:
          type: object
          additionalProperties: false
          required: [share_of_ln_beta_information]
          description: >-
            Present when the fit was maximum a posteriori: under the shipped population prior (the
            risk-bounded controller's default) or a ward's prior (`--prior FILE`, with which advice
            is also given from 4 h and 3 BG values on); absent under `--prior none` and the
            paper's controller. The prior's
            share of what is known of the insulin effect (ln beta): 0 when the data decided, 1
            when they added nothing. The prior's provenance is in the audit record's
            `settings.prior_provenance`.
          properties:
            share_of_ln_beta_information: { type: number, minimum: 0, maximum: 1 }
        basal_change:
          type: object
          additionalProperties: false
          required: [at, before_mg_dl, after_mg_dl, added_nutrition_mg_dl_per_h, statistic]
          description: >-
            Present when the fit followed a rise of basal glucose within the window (engine
            msg-lqg 10; warning `basal_glucose_rose`): BG has run far higher since the reading
            at `at`, so the fit's data are the window's with `added_nutrition_mg_dl_per_h`
            (negative) added to the nutrition before `at`, and `params` describe the patient
            since then. The negative log-likelihood is of those data.
          properties:
            at: { type: string, format: date-time }
            before_mg_dl: { type: number }
            after_mg_dl: { type: number }
            added_nutrition_mg_dl_per_h: { type: number }
            statistic: { type: number, description: "The likelihood ratio of the change against one basal glucose." }

    ForecastPoint:
      type: object
      additionalProperties: false
      required: [time, mean_mg_dl, low_mg_dl, high_mg_dl]
      properties:
        time: { $ref: '#/components/schemas/Instant' }
        mean_mg_dl: { type: number }
        low_mg_dl: { type: number, description: Mean minus 2 SD. }
        high_mg_dl: { type: number, description: Mean plus 2 SD. }

    RecommendationBody:
      type: object
      required: [id, patient_id, decision_time, created_at, engine_version, protocol, lqg, model, forecast, next_check_at, warnings, audit]
      properties:
        id: { type: string, format: uuid }
        patient_id: { type: string }
        decision_time: { $ref: '#/components/schemas/Instant' }
        created_at: { $ref: '#/components/schemas/Instant' }
        engine_version: { type: string }
        protocol: { $ref: '#/components/schemas/ProtocolAdvice' }
        lqg: { $ref: '#/components/schemas/Lqg' }
        model:
          oneOf:
            - { type: 'null' }
            - { $ref: '#/components/schemas/Model' }
        forecast:
          type: object
          additionalProperties: false
          required: [lqg, protocol]
          properties:
            lqg: { type: array, items: { $ref: '#/components/schemas/ForecastPoint' } }
            protocol: { type: array, items: { $ref: '#/components/schemas/ForecastPoint' } }
        next_check_at: { $ref: '#/components/schemas/Instant' }
        warnings:
          type: array
          items: { $ref: '#/components/schemas/Coded' }
        glucose_span_h:
          type: number
          minimum: 0
          description: Hours between the first and last BG of the 24 h window the fit saw (msg-lqg 4; absent in older records).
        order:
          type: object
          additionalProperties: false
          required: [rate_u_per_h]
          description: |
            CDS Hooks order-sign only: the rate of the draft insulin order being signed and its risk,
            from the same forecast as the advice (absent when the model is unavailable). msg-lqg 4.
          properties:
            rate_u_per_h: { type: number, minimum: 0 }
            risk: { $ref: '#/components/schemas/RiskOfRate' }
        glucose_unit_sent:
          type: string
          enum: [mg/dL, mmol/L]
          description: The unit of the window's latest reading as sent, the unit the card and the pages show BG in; every number of this JSON stays mg/dL (msg-lqg 6).
        excluded_readings:
          type: array
          description: Readings left out of the model's fit as implausible (warning `reading_excluded`); the chart and the clinical rules saw them (msg-lqg 6).
          items:
            type: object
            additionalProperties: false
            required: [time, value_mg_dl]
            properties:
              time: { $ref: '#/components/schemas/Instant' }
              value_mg_dl: { type: number }
        audit: { $ref: '#/components/schemas/Audit' }

    Recommendation:
      allOf:
        - { $ref: '#/components/schemas/RecommendationBody' }
      unevaluatedProperties: false

    Feedback:
      type: object
      additionalProperties: false
      required: [id, recommendation_id, created_at, key_id, request_id, outcome, rate_given_u_per_h, reason, corrects, superseded_by, audit]
      properties:
        id: { type: string, format: uuid }
        recommendation_id: { type: string, format: uuid }
        created_at: { $ref: '#/components/schemas/Instant' }
        key_id: { type: string }
        user: { type: string, description: 'The person the key is labelled with (`keys create --user`); absent for a shared role key.' }
        request_id: { type: string }
        outcome: { type: string, enum: [accepted, overridden] }
        arm: { type: string, enum: [lqg, protocol], description: The advice accepted; absent for overrides and when both advices were the same rate. }
        rate_given_u_per_h: { type: [number, 'null'] }
        reason: { type: [string, 'null'] }
        corrects: { type: [string, 'null'], description: The feedback this one corrects. }
        superseded_by: { type: [string, 'null'], description: The feedback that corrected this one; null for the current one. }
        audit: { $ref: '#/components/schemas/Audit' }

    StoredRecommendation:
      allOf:
        - { $ref: '#/components/schemas/RecommendationBody' }
      properties:
        window: { description: The input window exactly as received., type: object }
        feedback:
          type: array
          items: { $ref: '#/components/schemas/Feedback' }
      required: [window, feedback]
      unevaluatedProperties: false

    RecommendationList:
      type: object
      additionalProperties: false
      required: [items, next_cursor]
      properties:
        items:
          type: array
          items: { $ref: '#/components/schemas/Recommendation' }
        next_cursor: { type: [string, 'null'], description: Pass as `cursor` for the next page; null on the last page. }

    FeedbackRequest:
      type: object
      additionalProperties: false
      required: [outcome]
      properties:
        outcome: { type: string, enum: [accepted, overridden] }
        arm: { type: string, enum: [lqg, protocol], description: "Accepted: the advice accepted (or give its rate). Not with an override." }
        rate_given_u_per_h: { type: number, minimum: 0, maximum: 100, description: "Required when overridden; when accepted, must match the advice accepted." }
        reason: { type: string, minLength: 1, maxLength: 1000, description: Required when overridden. }
        corrects: { type: string, description: "The id of the current feedback this one corrects; required once feedback exists." }

    Verification:
      oneOf:
        - type: object
          additionalProperties: false
          required: [ok, records, verified_from, complete, head]
          properties:
            ok: { const: true }
            records: { type: integer, minimum: 0, description: 'Records that hold: verified earlier and now.' }
            verified_from: { type: integer, minimum: 0, description: Records verified by an earlier verification, from whose head this one started (0 for a full one). }
            complete: { type: boolean, description: False when the call stopped at its budget before the log's end. }
            head: { type: string, pattern: '^sha256:[0-9a-f]{64}$' }
        - type: object
          additionalProperties: false
          required: [ok, records, verified_from, complete, head, first_broken_sequence, reason]
          properties:
            ok: { const: false }
            records: { type: integer, minimum: 0, description: Records checked before the break. }
            verified_from: { type: integer, minimum: 0 }
            complete: { type: boolean }
            head: { type: string, description: The hash of the last good record. }
            first_broken_sequence: { type: integer, minimum: 1 }
            reason: { type: string }

    VerifyJob:
      type: object
      additionalProperties: false
      required: [id, state, started_at, checked, total]
      properties:
        id: { type: string }
        state: { type: string, enum: [running, done, failed], description: '`done`: see `result` for whether the log holds; `failed`: the database could not be read to the end.' }
        started_at: { type: string, format: date-time }
        finished_at: { type: string, format: date-time }
        checked: { type: integer, minimum: 0, description: Records checked so far. }
        total: { type: integer, minimum: 0, description: Records in the log when it started. }
        result: { $ref: '#/components/schemas/Verification' }
        error: { type: string }

    AccessLogPage:
      type: object
      additionalProperties: false
      required: [items, next_cursor]
      properties:
        items:
          type: array
          items:
            type: object
            additionalProperties: false
            required: [seq, at, key_id, user, action, target]
            properties:
              seq: { type: integer, minimum: 1 }
              at: { type: string, format: date-time, description: When (UTC). }
              key_id: { type: string }
              user: { type: [string, 'null'], description: The key's person at the time, when it names one. }
              action: { type: string }
              target: { type: string, description: 'The record, the patient or the query read (`-`: none).' }
              patient_id: { type: string }
        next_cursor: { type: [string, 'null'], description: Absent (null) on the last page. }

    ProtocolSummary:
      type: object
      required: [id, name, version, source, target_mg_dl, hold_threshold_mg_dl, rate_increment_u_per_h]
      properties:
        id: { type: string }
        name: { type: string }
        version: { type: string }
        source: { type: string }
        target_mg_dl: { $ref: '#/components/schemas/TargetRange' }
        hold_threshold_mg_dl: { type: number }
        rate_increment_u_per_h: { type: number }

    ProtocolList:
      type: object
      additionalProperties: false
      required: [items]
      properties:
        items:
          type: array
          items:
            allOf: [{ $ref: '#/components/schemas/ProtocolSummary' }]
            unevaluatedProperties: false

    ProtocolDetail:
      allOf:
        - { $ref: '#/components/schemas/ProtocolSummary' }
      properties:
        rules:
          type: array
          items:
            type: object
            additionalProperties: false
            required: [state, bg_mg_dl, previous_bg_mg_dl, change_mg_dl_per_h, lowest_bg_since_stop_mg_dl, text, call_physician]
            properties:
              state: { type: string, enum: [not_on_insulin, in_hold, running] }
              bg_mg_dl: { type: string, description: "An interval, such as (150, 200)." }
              previous_bg_mg_dl: { type: [string, 'null'] }
              change_mg_dl_per_h: { type: [string, 'null'] }
              lowest_bg_since_stop_mg_dl: { type: [string, 'null'] }
              text: { type: string }
              call_physician: { type: boolean }
      required: [rules]
      unevaluatedProperties: false

    Health:
      type: object
      additionalProperties: false
      required: [status]
      properties:
        status: { type: string, enum: [ok, ready] }

    CdsDiscovery:
      type: object
      required: [services]
      properties:
        services:
          type: array
          items:
            type: object
            required: [hook, id, description]
            properties:
              hook: { type: string }
              id: { type: string }
              title: { type: string }
              description: { type: string }
              prefetch: { type: object, additionalProperties: { type: string } }

    CdsRequest:
      type: object
      required: [hook, hookInstance, context]
      properties:
        hook: { type: string }
        hookInstance: { type: string, format: uuid }
        fhirServer: { type: string }
        fhirAuthorization: { type: object }
        context:
          type: object
          required: [userId, patientId]
          properties:
            userId: { type: string }
            patientId: { type: string }
            encounterId: { type: string }
            draftOrders: { type: object }
        prefetch: { type: object }

    CdsResponse:
      type: object
      required: [cards]
      properties:
        cards:
          type: array
          items:
            type: object
            required: [summary, indicator, source]
            properties:
              uuid: { type: string, format: uuid }
              summary: { type: string, maxLength: 139 }
              indicator: { type: string, enum: [info, warning, critical] }
              detail: { type: string }
              source:
                type: object
                required: [label]
                properties:
                  label: { type: string }
                  topic: { type: object }
              suggestions: { type: array, items: { type: object } }
              selectionBehavior: { type: string, enum: [at-most-one, any] }
              overrideReasons: { type: array, items: { type: object } }
              links: { type: array, items: { type: object } }

    Problem:
      type: object
      description: RFC 9457 problem details.
      additionalProperties: false
      required: [type, title, status, code, detail]
      properties:
        type: { type: string, format: uri-reference }
        title: { type: string }
        status: { type: integer, minimum: 400, maximum: 599 }
        code: { type: string, description: Stable machine code. }
        detail: { type: string }
        errors:
          type: array
          items:
            type: object
            additionalProperties: false
            required: [pointer, code, message]
            properties:
              pointer: { type: string, description: JSON pointer (RFC 6901) of the offending field. }
              code: { type: string }
              message: { type: string }
