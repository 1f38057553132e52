openapi: 3.0.3
info:
  title: levee
  version: 0.1.0
  description: |
    Coupled DEM / pore-fluid simulation of flood-induced failure of levees and hydraulic
    structures, as OGC API - Processes - Part 1: Core 1.0 (OGC 18-062r2) with the conformance
    classes core, ogc-process-description, json, oas30, job-list and dismiss, plus levee's
    extensions: a live stream per job, the trajectory (MCAP), the probe series, plots, health and
    metrics. Writes need an API key (`Authorization: Bearer KEY`) when the server binds a
    non-loopback address.
  license:
    name: see the repository
servers:
  - url: /
tags:
  - name: Capabilities
  - name: Processes
  - name: Jobs
  - name: Extensions
paths:
  /:
    get:
      tags: [Capabilities]
      summary: Landing page
      operationId: getLandingPage
      parameters:
        - name: f
          in: query
          required: false
          description: >-
            json (links for clients) or html (a page for a person); without it, HTML when the
            Accept header asks for text/html before application/json (as a browser's does).
          schema: { type: string, enum: [json, html] }
      responses:
        '200':
          description: Links to the API definition, conformance, processes and jobs.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/landingPage' }
            text/html:
              schema: { type: string }
        '400':
          $ref: '#/components/responses/BadRequest'
  /dashboard:
    get:
      tags: [Capabilities]
      summary: The dashboard (HTML)
      operationId: getDashboard
      responses:
        '200':
          description: 'The page: jobs, submission, live plots and a side view of the particles.'
          content:
            text/html:
              schema: { type: string }
  /conformance:
    get:
      tags: [Capabilities]
      summary: Conformance classes
      operationId: getConformanceClasses
      responses:
        '200':
          description: The conformance classes this server implements.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/confClasses' }
  /api:
    get:
      tags: [Capabilities]
      summary: This API definition
      operationId: getApiDefinition
      responses:
        '200':
          description: The OpenAPI 3.0 document.
          content:
            application/vnd.oai.openapi+json;version=3.0:
              schema: { type: object }
  /processes:
    get:
      tags: [Processes]
      summary: Processes
      operationId: getProcesses
      responses:
        '200':
          description: The processes (levee-failure, levee-fragility, levee-screening, echo).
          content:
            application/json:
              schema: { $ref: '#/components/schemas/processList' }
  /processes/{processID}:
    get:
      tags: [Processes]
      summary: Process description
      operationId: getProcessDescription
      parameters:
        - $ref: '#/components/parameters/processID'
      responses:
        '200':
          description: The process with its inputs and outputs.
          content:
            application/json:
              schema: { $ref: '#/components/schemas/process' }
        '404': { $ref: '#/components/responses/NotFound' }
  /processes/{processID}/execution:
    post:
      tags: [Processes]
      summary: Execute a process
      description: |
        `levee-failure` runs asynchronously: 201 with the job's statusInfo and its Location.
        `levee-fragility` (inputs `ensemble`: a scenario with an `ensemble` object) queues its
        members as levee-failure jobs and answers 201 with the ensemble's own job; its results
        are the fragility curves once every member has ended.
        `echo` answers at once (200 with its outputs) unless `Prefer: respond-async` is sent.
      operationId: execute
      parameters:
        - $ref: '#/components/parameters/processID'
        - $ref: '#/components/parameters/apiKey'
        - name: Prefer
          in: header
          required: false
          schema: { type: string }
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: '#/components/schemas/execute' }
      responses:
        '200':
          description: Outputs of a synchronous execution (echo).
          content:
            application/json:
              schema: { type: object }
        '201':
          description: The job was created.
          headers:
            Location:
              schema: { type: string }
          content:
            application/json:
              schema: { $ref: '#/components/schemas/statusInfo' }
        '400': { $ref: '#/components/responses/BadRequest' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/NotFound' }
        '413': { $ref: '#/components/responses/TooLarge' }
        '429': { $ref: '#/components/responses/TooMany' }
        '503': { $ref: '#/components/responses/Unavailable' }
  /jobs:
    get:
      tags: [Jobs]
      summary: Jobs, newest first
      operationId: getJobs
      parameters:
        - name: status
          in: query
          required: false
          description: The statuses to list (repeated, or comma-separated in one value).
          style: form
          explode: true
          schema:
            type: array
            items: { type: string, enum: [accepted, running, successful, failed, dismissed] }
        - name: processID
          in: query
          required: false
          schema: { type: string }
        - name: type
          in: query
          required: false
          schema: { type: string, enum: [process] }
        - name: members
          in: query
          required: false
          description: false leaves out the members of ensembles; each ensemble's parent job stays, and its fragility (/jobs/{jobID}/fragility) lists its members with their status.
          schema: { type: string, enum: ['true', 'false'], default: 'true' }
        - name: limit
          in: query
          required: false
          schema: { type: integer, minimum: 1, maximum: 1000, default: 10 }
        - name: offset
          in: query
          required: false
          schema: { type: integer, format: int64, minimum: 0, maximum: 9223372036854775807, default: 0 }
        - $ref: '#/components/parameters/apiKey'
      responses:
        '200':
          description: A page of jobs with next/prev links (where keys are required, the key's own jobs; an admin key's, all).
          content:
            application/json:
              schema: { $ref: '#/components/schemas/jobList' }
        '400': { $ref: '#/components/responses/BadRequest' }
        '401': { $ref: '#/components/responses/Unauthorized' }
  /jobs/{jobID}:
    get:
      tags: [Jobs]
      summary: A job's status
      operationId: getStatus
      parameters:
        - $ref: '#/components/parameters/jobID'
        - $ref: '#/components/parameters/apiKey'
      responses:
        '200':
          description: statusInfo
          content:
            application/json:
              schema: { $ref: '#/components/schemas/statusInfo' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/NotFound' }
    delete:
      tags: [Jobs]
      summary: Dismiss a job
      description: A queued job is dismissed at once, a running one stops within 2 seconds, a finished one's results are removed.
      operationId: dismiss
      parameters:
        - $ref: '#/components/parameters/jobID'
        - $ref: '#/components/parameters/apiKey'
      responses:
        '200':
          description: statusInfo with status dismissed
          content:
            application/json:
              schema: { $ref: '#/components/schemas/statusInfo' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '403': { $ref: '#/components/responses/Forbidden' }
        '404': { $ref: '#/components/responses/NotFound' }
  /jobs/{jobID}/results:
    get:
      tags: [Jobs]
      summary: A job's results
      operationId: getResult
      parameters:
        - $ref: '#/components/parameters/jobID'
        - $ref: '#/components/parameters/apiKey'
      responses:
        '200':
          description: The summary inline and links to the trajectory, probes and plots.
          content:
            application/json:
              schema: { type: object }
        '404': { $ref: '#/components/responses/NotFound' }
        '410': { $ref: '#/components/responses/Gone' }
        '401': { $ref: '#/components/responses/Unauthorized' }
        '424': { $ref: '#/components/responses/JobFailed' }
  /jobs/{jobID}/stream:
    get:
      tags: [Extensions]
      summary: Live stream (WebSocket)
      description: |
        Upgrade to a WebSocket of JSON text messages with a `type`: `status` first, the frames
        so far, then `probe`, `event`, `particles`, `structure` (the structure's pose and box,
        one per probe sample), `fluid` (the pore water's vertical section, with each particle
        frame), `status` and `lagged` as they come; a final `status` before close. Of the
        `structure` and `fluid` snapshots the frames so far hold the latest only.
      operationId: getStream
      parameters:
        - $ref: '#/components/parameters/jobID'
        - $ref: '#/components/parameters/apiKey'
      responses:
        '101':
          description: Switching to the WebSocket protocol.
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/NotFound' }
        '426':
          description: A request without the WebSocket upgrade, for a job that exists.
          content:
            application/problem+json:
              schema: { $ref: '#/components/schemas/exception' }
  /jobs/{jobID}/foxglove:
    get:
      tags: [Extensions]
      summary: Live job over the Foxglove WebSocket protocol
      description: |
        Upgrade with subprotocol `foxglove.sdk.v1` or `foxglove.websocket.v1`: serverInfo and
        advertise (`/probes`, `/events` as JSON; `/particles` as foxglove.PointCloud, `/tf`
        as foxglove.FrameTransform, `/structure` as foxglove.SceneUpdate, `/fluid` as
        foxglove.Grid), then binary message frames for the subscribed channels, the frames so
        far first; closed with the final status as the reason when the job ends.
      operationId: getFoxglove
      parameters:
        - $ref: '#/components/parameters/jobID'
        - $ref: '#/components/parameters/apiKey'
      responses:
        '101':
          description: Switching to the WebSocket protocol.
        '401': { $ref: '#/components/responses/Unauthorized' }
        '404': { $ref: '#/components/responses/NotFound' }
        '426':
          description: A request without the WebSocket upgrade, for a job that exists.
          content:
            application/problem+json:
              schema: { $ref: '#/components/schemas/exception' }
  /jobs/{jobID}/trajectory.mcap:
    get:
      tags: [Extensions]
      summary: The trajectory (MCAP), with Range requests
      operationId: getTrajectory
      parameters:
        - $ref: '#/components/parameters/jobID'
      responses:
        '200':
          description: The MCAP file (the partial file while the job runs).
          content:
            application/x-mcap:
              schema: { type: string, format: binary }
        '206':
          description: A range of it.
          content:
            application/x-mcap:
              schema: { type: string, format: binary }
        '404': { $ref: '#/components/responses/NotFound' }
        '416':
          description: Range not satisfiable.
  /jobs/{jobID}/probes:
    get:
      tags: [Extensions]
      summary: The probe series
      operationId: getProbes
      parameters:
        - $ref: '#/components/parameters/jobID'
        - name: f
          in: query
          required: false
          description: json (columns) or csv (the probe table as written).
          schema: { type: string, enum: [json, csv] }
        - name: format
          in: query
          required: false
          description: >-
            As f (and it wins where both are given), or a format for flood-forecasting platforms: pi-xml and pi-json (Delft-FEWS
            PI time series, one series per probe and location), csv-long (one row per value).
          schema: { type: string, enum: [json, csv, pi-xml, pi-json, csv-long] }
        - name: t0
          in: query
          required: false
          description: The time of prototype time zero for pi-xml, pi-json and csv-long (RFC 3339; 1970-01-01T00:00:00Z by default).
          schema: { type: string, format: date-time }
      responses:
        '200':
          description: The probe series (prototype units).
          content:
            application/json:
              schema: { type: object }
            text/csv:
              schema: { type: string }
            application/xml:
              schema: { type: string }
        '400': { $ref: '#/components/responses/BadRequest' }
        '404': { $ref: '#/components/responses/NotFound' }
  /jobs/{jobID}/plots/{file}:
    get:
      tags: [Extensions]
      summary: A figure of a job
      description: >-
        The probe figures (levels.svg, settlement_tilt.svg, uplift.svg,
        toe_porosity_gradient.svg, exit_gradient_safety.svg, uplift_profile.svg) of a running
        job, or against time, are drawn on request from its probe table so far, with its
        scenario's failure criteria; the other files (PNG, particles_side) are those drawn
        when the job ended.
      operationId: getPlot
      parameters:
        - $ref: '#/components/parameters/jobID'
        - name: file
          in: path
          required: true
          schema: { type: string, pattern: '^[A-Za-z0-9_-]+[.](png|svg)$' }
        - name: x
          in: query
          required: false
          description: The probe figures' x axis (the rise's head difference, or time).
          schema: { type: string, enum: [head_difference, time] }
        - $ref: '#/components/parameters/apiKey'
      responses:
        '200':
          description: The figure.
          content:
            image/png:
              schema: { type: string, format: binary }
            image/svg+xml:
              schema: { type: string }
        '400': { $ref: '#/components/responses/BadRequest' }
        '404': { $ref: '#/components/responses/NotFound' }
  /jobs/{jobID}/fragility:
    get:
      tags: [Extensions]
      summary: An ensemble's fragility curves
      description: >-
        The fragility of a levee-fragility job once its members have ended: per member its
        seed, draws and heads; P(failure by H) and P(first settlement by H) with Wilson bands;
        the censored log-normal fit; the probes' bands. `f=csv` gives the curves as CSV;
        `format=pi-xml|pi-json|csv-long` gives them as Delft-FEWS time series along the rise
        (each level at the time the rise first reached it, with the levels as series beside
        the probabilities).
      operationId: getFragility
      parameters:
        - $ref: '#/components/parameters/jobID'
        - name: f
          in: query
          required: false
          schema: { type: string, enum: [json, csv] }
        - name: format
          in: query
          required: false
          description: The curves as time series along the rise, for flood-forecasting platforms (wins over f).
          schema: { type: string, enum: [pi-xml, pi-json, csv-long] }
        - name: t0
          in: query
          required: false
          description: The time the rise starts at in those (RFC 3339; 1970-01-01T00:00:00Z by default).
          schema: { type: string, format: date-time }
        - $ref: '#/components/parameters/apiKey'
      responses:
        '200':
          description: The fragility.
          content:
            application/json:
              schema: { type: object }
            text/csv:
              schema: { type: string }
            application/xml:
              schema: { type: string }
        '400': { $ref: '#/components/responses/BadRequest' }
        '404': { $ref: '#/components/responses/NotFound' }
  /healthz:
    get:
      tags: [Extensions]
      summary: Liveness
      operationId: getHealth
      responses:
        '200':
          description: The process answers.
          content:
            application/json:
              schema: { type: object }
  /readyz:
    get:
      tags: [Extensions]
      summary: Readiness (database reachable, workers alive)
      operationId: getReady
      responses:
        '200':
          description: Ready.
          content:
            application/json:
              schema: { type: object }
        '503':
          description: Not ready.
          content:
            application/json:
              schema: { type: object }
  /metrics:
    get:
      tags: [Extensions]
      summary: Prometheus metrics
      operationId: getMetrics
      responses:
        '200':
          description: OpenMetrics text.
          content:
            application/openmetrics-text:
              schema: { type: string }
components:
  parameters:
    processID:
      name: processID
      in: path
      required: true
      schema: { type: string }
    jobID:
      name: jobID
      in: path
      required: true
      schema: { type: string }
    apiKey:
      name: api_key
      in: query
      required: false
      description: The API key, for clients that cannot set headers (browsers' WebSockets).
      schema: { type: string }
  responses:
    BadRequest:
      description: Invalid request; every problem is listed with its JSON pointer.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/exception' }
    Unauthorized:
      description: An API key is needed or unknown.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/exception' }
    NotFound:
      description: No such process, job or resource.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/exception' }
    Gone:
      description: The job was dismissed.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/exception' }
    TooLarge:
      description: The request body is over the limit.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/exception' }
    Forbidden:
      description: The job belongs to another API key; only that key or an admin key may dismiss it.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/exception' }
    TooMany:
      description: The API key has as many jobs as it may, or the queue is full (then with a Retry-After header).
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/exception' }
    Unavailable:
      description: The server is shutting down.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/exception' }
    JobFailed:
      description: The job failed (424 Failed Dependency, not a server error); the detail says why.
      content:
        application/problem+json:
          schema: { $ref: '#/components/schemas/exception' }
  schemas:
    link:
      type: object
      required: [href]
      properties:
        href: { type: string }
        rel: { type: string }
        type: { type: string }
        title: { type: string }
    landingPage:
      type: object
      required: [links]
      properties:
        title: { type: string }
        description: { type: string }
        links: { type: array, items: { $ref: '#/components/schemas/link' } }
    confClasses:
      type: object
      required: [conformsTo]
      properties:
        conformsTo: { type: array, items: { type: string } }
    processSummary:
      type: object
      required: [id, version]
      properties:
        id: { type: string }
        title: { type: string }
        description: { type: string }
        version: { type: string }
        jobControlOptions: { type: array, items: { type: string, enum: [sync-execute, async-execute, dismiss] } }
        outputTransmission: { type: array, items: { type: string, enum: [value, reference] } }
        links: { type: array, items: { $ref: '#/components/schemas/link' } }
    process:
      allOf:
        - $ref: '#/components/schemas/processSummary'
        - type: object
          properties:
            inputs: { type: object, additionalProperties: { type: object } }
            outputs: { type: object, additionalProperties: { type: object } }
    processList:
      type: object
      required: [processes, links]
      properties:
        processes: { type: array, items: { $ref: '#/components/schemas/processSummary' } }
        links: { type: array, items: { $ref: '#/components/schemas/link' } }
    execute:
      type: object
      additionalProperties: false
      required: [inputs]
      properties:
        inputs:
          type: object
          description: 'For levee-failure, `scenario`: the scenario document, or {"value": document}; for levee-fragility, `ensemble`: the ensemble document.'
          additionalProperties: true
        outputs: { type: object }
        response: { type: string, enum: [document, raw] }
        subscriber: { type: object }
    statusInfo:
      type: object
      required: [jobID, status, type]
      properties:
        processID: { type: string }
        type: { type: string, enum: [process] }
        jobID: { type: string }
        status: { type: string, enum: [accepted, running, successful, failed, dismissed] }
        message: { type: string }
        progress: { type: integer, minimum: 0, maximum: 100 }
        created: { type: string, format: date-time }
        started: { type: string, format: date-time }
        finished: { type: string, format: date-time }
        updated: { type: string, format: date-time }
        backend: { type: string, enum: [cpu, gpu], description: "The DEM backend the job asks for (its scenario's dem.backend): only a worker of that backend claims it. Absent: any worker." }
        links: { type: array, items: { $ref: '#/components/schemas/link' } }
        warnings:
          description: "In the 201 answer that creates a job only, where its scenario (an ensemble's first member) is valid but outside the range in which the model is meant to work: what `levee validate` warns of, each at its pointer in the request."
          type: array
          items:
            type: object
            required: [pointer, reason]
            properties:
              pointer: { type: string }
              reason: { type: string }
    jobList:
      type: object
      required: [jobs, links]
      properties:
        jobs: { type: array, items: { $ref: '#/components/schemas/statusInfo' } }
        numberMatched: { type: integer }
        links: { type: array, items: { $ref: '#/components/schemas/link' } }
    exception:
      type: object
      required: [type]
      properties:
        type: { type: string }
        title: { type: string }
        status: { type: integer }
        detail: { type: string }
        instance: { type: string }
        problems:
          type: array
          items:
            type: object
            required: [pointer, reason]
            properties:
              pointer: { type: string }
              reason: { type: string }
