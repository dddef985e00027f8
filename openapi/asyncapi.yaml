# AsyncAPI 3.0 description of driftcast's three WebSockets. Every payload refers to a named
# schema of the OpenAPI document beside this file (generated from the code: `driftcast openapi`);
# tests/api/schemas.rs checks that each reference resolves and that the messages the server
# really sends and accepts validate against them.
asyncapi: 3.0.0
info:
  title: driftcast WebSockets
  version: 0.1.0
  description: |
    JSON text messages, one per WebSocket text frame, each an object with a `type` tag.
    Binary frames close the stream with 1003, invalid UTF-8 any socket with 1007, messages over
    the limit with 1009. Every socket is pinged (DRIFTCAST_STREAM_PING_INTERVAL_MS) and closed
    with 1001 "idle timeout" when nothing, not even a pong, came for
    DRIFTCAST_STREAM_IDLE_TIMEOUT_MS; 1001 "server shutting down" at shutdown; 1008 when its
    replies stay unread past DRIFTCAST_STREAM_MAX_LAG_MS (a client that does not read).
    A plain HTTP GET on these addresses gets a 426 problem (see openapi.json).
  license:
    name: MIT OR Apache-2.0
defaultContentType: application/json
servers:
  local:
    host: 127.0.0.1:8080
    protocol: ws
    description: A local `driftcast serve` (DRIFTCAST_ADDR).
channels:
  stream:
    address: /v1/stream
    title: One vehicle's live error moments
    description: |
      Start with `start`, then send `step`, `steps` and `fix` with consecutive seq numbers from 1.
      Duplicates are acknowledged (`ack`), gaps refused (`error` with `expected`); a bad message
      gets an `error` reply and the session goes on. Reconnecting with the same `vehicle_id`
      within the session TTL resumes; a second connection for a connected vehicle takes it over
      (the old one closes with 4000). Close codes: 1001 idle or shutting down, 1003 binary frame,
      1007 invalid UTF-8, 1008 slow reader, 1009 message too big, 1013 too many sessions.
      Live honesty (docs/math.md §8): every `fix` is answered by a `fix_ack` before the moments
      that restart from it. From the second fix on (the first places the nominal pose) and when
      steps came since the last fix, it scores the dead-reckoned error the fix reveals against
      each model's covariance plus the fix's own `cov`, and carries each model's running coverage
      of the vehicle's fixes at the session's `confidence`; a `miscalibrated` alert is sent when
      the lead model's count of fixes inside leaves the band an honest model stays in with 95 %
      probability (exact binomial), and again when it returns. A fix whose `x` or `y` is beyond
      ±1e9 m, or whose `cov` has an entry above 1e12 m² in magnitude (or not finite), is refused
      with an `invalid_field` error naming it (`/x`, `/cov/0/0`, …); every number the server
      sends is finite (a NEES too large for an f64 is `null`, as documented on `FixScore`).

      The alert forecast. With an `alert`, the moments (and an `alert` back below the radius)
      carry `forecast_step`, the seq at which the ellipse would cross the radius if the step of
      seq `forecast_seq` repeated, and `forecast_seq`. One message spends at most 1,000 model
      steps on the forecast: a crossing within 250 steps is always forecast for the message's
      own seq (within 1,000 when no older forecast is being completed), and so is any, once one
      is complete, while the steps repeat exactly; a farther look
      (up to `forecast_horizon`, 100,000 steps) is completed over the next messages, and
      meanwhile the last complete forecast is sent with the earlier seq it is for
      (`forecast_seq` < `seq`; null before the first complete one after the start or a fix). How
      far behind it is depends on how many messages carried the steps, so a forecast is the
      one computation exactly for `forecast_seq`, not a function of `seq` alone.

      What an acknowledgement promises. A reply (`moments`, `ack`, `fix_ack`) means the message
      was applied, in memory, on the replica that answered: it outlives the connection (resume
      within the TTL) but not that replica. With a shared store (`--database-url`, replicas
      behind a gateway) each replica checkpoints its changed sessions every
      `--stream-checkpoint-ms` (default 500 ms) and then sends `checkpointed` with the last seq
      the checkpoint holds: that much is durable and survives the replica's death. A logger keeps
      what it sent after the last `checkpointed` seq (on a single node, what it sent after the
      last reply) and, after any reconnect — through the gateway to whichever replica — resends
      from the `started` seq + 1; what the new replica already has is acknowledged as duplicate
      and applied once. The session then ends with the bits of an uninterrupted one. Open the
      connection as `/v1/stream?vehicle_id=ID` so that a gateway can route a vehicle to one
      replica (deploy/nginx.conf); the `start` must then name the same vehicle.
    messages:
      start: {$ref: '#/components/messages/start'}
      step: {$ref: '#/components/messages/step'}
      steps: {$ref: '#/components/messages/steps'}
      fix: {$ref: '#/components/messages/fix'}
      started: {$ref: '#/components/messages/started'}
      moments: {$ref: '#/components/messages/moments'}
      ack: {$ref: '#/components/messages/ack'}
      alert: {$ref: '#/components/messages/alert'}
      distance_alert: {$ref: '#/components/messages/distance_alert'}
      localization_alert: {$ref: '#/components/messages/localization_alert'}
      fix_ack: {$ref: '#/components/messages/fix_ack'}
      miscalibrated: {$ref: '#/components/messages/miscalibrated'}
      checkpointed: {$ref: '#/components/messages/checkpointed'}
      error: {$ref: '#/components/messages/error'}
  jobEvents:
    address: /v1/jobs/{id}/events
    title: A Monte Carlo job's live progress
    description: |
      A `snapshot` on connect, `progress` at most every 250 ms, then one final `succeeded`,
      `failed` or `cancelled` and a normal close (1000); 1001 when the server shuts down.
      A watcher of a job that has already ended gets only its final message, then the close.
      The final message carries the job's `duration_s` and its mean `sample_steps_per_s`.
      Messages sent to the server are ignored.
    parameters:
      id:
        description: The job id (from `POST /v1/jobs`).
    messages:
      snapshot: {$ref: '#/components/messages/jobSnapshot'}
      progress: {$ref: '#/components/messages/jobProgress'}
      succeeded: {$ref: '#/components/messages/jobSucceeded'}
      failed: {$ref: '#/components/messages/jobFailed'}
      cancelled: {$ref: '#/components/messages/jobCancelled'}
  fleetEvents:
    address: /v1/vehicles/events
    title: The fleet view, live
    description: |
      A `snapshot` of every vehicle on connect, then `vehicle` whenever one changes (at most
      every 250 ms per vehicle) and `vehicle_removed` when a detached session expires.
      Messages sent to the server are ignored; 1001 when the server shuts down.
    messages:
      snapshot: {$ref: '#/components/messages/fleetSnapshot'}
      vehicle: {$ref: '#/components/messages/fleetVehicle'}
      vehicleRemoved: {$ref: '#/components/messages/fleetVehicleRemoved'}
operations:
  receiveStreamInput:
    action: receive
    title: The server receives a vehicle's odometry
    channel: {$ref: '#/channels/stream'}
    messages:
      - {$ref: '#/channels/stream/messages/start'}
      - {$ref: '#/channels/stream/messages/step'}
      - {$ref: '#/channels/stream/messages/steps'}
      - {$ref: '#/channels/stream/messages/fix'}
    reply:
      channel: {$ref: '#/channels/stream'}
      messages:
        - {$ref: '#/channels/stream/messages/started'}
        - {$ref: '#/channels/stream/messages/moments'}
        - {$ref: '#/channels/stream/messages/ack'}
        - {$ref: '#/channels/stream/messages/fix_ack'}
        - {$ref: '#/channels/stream/messages/error'}
  sendStreamAlert:
    action: send
    title: The server warns that the error ellipse crossed the alert radius
    channel: {$ref: '#/channels/stream'}
    messages:
      - {$ref: '#/channels/stream/messages/alert'}
  sendStreamDistanceAlert:
    action: send
    title: The server warns that the vehicle drove too far since its last fix
    description: |
      Sent when the start's `alert` has `max_distance_m`: at the step where the distance driven
      since the last fix (or the start; the sum of the steps' |v|) first passes it
      (`exceeded: true`), and at the fix that ends that run (`exceeded: false`). The moments then
      carry `distance_since_fix_m`. The rule needs no noise model (Eagleye's `th_dr_distance`);
      set it beside `radius_m`, or alone.
    channel: {$ref: '#/channels/stream'}
    messages:
      - {$ref: '#/channels/stream/messages/distance_alert'}
  sendStreamLocalizationAlert:
    action: send
    title: The server reports a change of the Autoware-style localization level
    description: |
      Sent when the start message has `localization`: whenever the lead model's long-radius or
      lateral level (ok / warn / error at the thresholds, default Autoware's 1.2/1.5 m and
      0.25/0.3 m at 3σ) changes, either way.
    channel: {$ref: '#/channels/stream'}
    messages:
      - {$ref: '#/channels/stream/messages/localization_alert'}
  sendStreamMiscalibrated:
    action: send
    title: The server warns that a vehicle's noise model no longer holds its fixes
    description: |
      Sent at a fix when the lead model's coverage of the scored fixes leaves its honest band
      (`miscalibrated: true`), and at the fix where it comes back (`false`). The test is repeated
      at every fix, so over a long session an honest model crosses the band now and then.
    channel: {$ref: '#/channels/stream'}
    messages:
      - {$ref: '#/channels/stream/messages/miscalibrated'}
  sendStreamCheckpointed:
    action: send
    title: The server says how much of a vehicle's stream is durable
    description: |
      Only with a shared store (`--database-url`): after each checkpoint of the session that
      holds new steps. Everything up to `seq` survives the death of the replica.
    channel: {$ref: '#/channels/stream'}
    messages:
      - {$ref: '#/channels/stream/messages/checkpointed'}
  sendJobEvents:
    action: send
    title: The server pushes a job's progress
    channel: {$ref: '#/channels/jobEvents'}
    messages:
      - {$ref: '#/channels/jobEvents/messages/snapshot'}
      - {$ref: '#/channels/jobEvents/messages/progress'}
      - {$ref: '#/channels/jobEvents/messages/succeeded'}
      - {$ref: '#/channels/jobEvents/messages/failed'}
      - {$ref: '#/channels/jobEvents/messages/cancelled'}
  sendFleetEvents:
    action: send
    title: The server pushes fleet changes
    channel: {$ref: '#/channels/fleetEvents'}
    messages:
      - {$ref: '#/channels/fleetEvents/messages/snapshot'}
      - {$ref: '#/channels/fleetEvents/messages/vehicle'}
      - {$ref: '#/channels/fleetEvents/messages/vehicleRemoved'}
components:
  messages:
    start:
      name: start
      title: Start
      summary: Open (or resume) the session of one vehicle; the first message of a connection. Its noise object is the one of predictions (densities, systematic errors); rate_hz gives steps without time a duration.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/StartMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: start
    step:
      name: step
      title: Step
      summary: One odometry step, with an optional duration dt (s).
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/StepMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: step
    steps:
      name: steps
      title: Steps
      summary: Consecutive steps, columnar, with optional pose times t (len(v) + 1) or durations dt.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/StepsMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: steps
    fix:
      name: fix
      title: Fix
      summary: A position fix; it consumes a seq.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/FixMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: fix
    started:
      name: started
      title: Started
      summary: The session is open.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/StartedMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: started
    moments:
      name: moments
      title: Moments
      summary: Error moments after a step or fix.
      description: >-
        Per model, the position error's mean, variances and covariance, and the heading error's
        mean (`mean_heading`, rad), variance (`var_heading`, rad²) and covariances with the x and
        y errors (`cov_x_heading`, `cov_y_heading`, m·rad), null for the paper's model, which has
        no heading terms (docs/math.md §2.5).
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/MomentsMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: moments
    ack:
      name: ack
      title: Ack
      summary: A duplicate was skipped.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/AckMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: ack
    alert:
      name: alert
      title: Alert
      summary: The alert ellipse crossed the radius (or came back inside).
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/AlertMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: alert
    distance_alert:
      name: distance_alert
      title: Distance alert
      summary: The distance since the last fix passed the limit (or a fix ended the run).
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/DistanceAlertMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: distance_alert
    localization_alert:
      name: localization_alert
      title: Localization alert
      summary: The lead model's long-radius or lateral level changed.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/LocalizationAlertMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: localization_alert
    fix_ack:
      name: fix_ack
      title: Fix acknowledgement
      summary: What a fix revealed - the dead-reckoned error and each model's score and coverage.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/FixAckMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: fix_ack
    miscalibrated:
      name: miscalibrated
      title: Miscalibrated
      summary: The lead model's coverage of the fixes left (or re-entered) its honest band.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/MiscalibratedMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: miscalibrated
    checkpointed:
      name: checkpointed
      title: Checkpointed
      summary: Everything up to `seq` is in the shared store (durable).
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/CheckpointedMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: checkpointed
    error:
      name: error
      title: Error
      summary: A message was refused; the session goes on.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/ErrorMessage'
          - type: object
            required: [type]
            properties:
              type:
                const: error
    jobSnapshot:
      name: snapshot
      title: Job snapshot
      summary: The job as it is, on connect.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/JobEvent'
          - type: object
            required: [type]
            properties:
              type:
                const: snapshot
    jobProgress:
      name: progress
      title: Job progress
      summary: Runs done, speed, ETA and the partial moments.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/JobEvent'
          - type: object
            required: [type]
            properties:
              type:
                const: progress
    jobSucceeded:
      name: succeeded
      title: Job succeeded
      summary: Final; the result is at result_url; duration_s and the mean sample_steps_per_s.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/JobEvent'
          - type: object
            required: [type]
            properties:
              type:
                const: succeeded
    jobFailed:
      name: failed
      title: Job failed
      summary: Final; see error.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/JobEvent'
          - type: object
            required: [type]
            properties:
              type:
                const: failed
    jobCancelled:
      name: cancelled
      title: Job cancelled
      summary: Final.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/JobEvent'
          - type: object
            required: [type]
            properties:
              type:
                const: cancelled
    fleetSnapshot:
      name: snapshot
      title: Fleet snapshot
      summary: Every vehicle, once, on connect.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/FleetSnapshot'
          - type: object
            required: [type]
            properties:
              type:
                const: snapshot
    fleetVehicle:
      name: vehicle
      title: Vehicle changed
      summary: One vehicle changed.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/VehicleUpdate'
          - type: object
            required: [type]
            properties:
              type:
                const: vehicle
    fleetVehicleRemoved:
      name: vehicle_removed
      title: Vehicle removed
      summary: A detached session expired.
      contentType: application/json
      payload:
        allOf:
          - $ref: './openapi.json#/components/schemas/VehicleRemoved'
          - type: object
            required: [type]
            properties:
              type:
                const: vehicle_removed
