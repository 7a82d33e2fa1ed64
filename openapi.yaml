openapi: 3.1.0
info:
  title: R-DMesh animation service
  description: Animate a static 3D mesh (GLB) to follow a monocular video. Jobs are
    queued and polled. Every error is application/problem+json with a stable `code`
    (docs/errors.md).
  version: 0.1.0
paths:
  /animate:
    post:
      tags:
      - jobs
      summary: Submit an animation job
      description: 'Upload a mesh (``mesh``) and a video (``video``) with optional
        parameters; the job is queued.


        ``video`` may also be a still image (PNG, JPEG, WebP, AVIF): pose retargeting,
        whose results add

        ``posed.glb``. A video longer than the model''s window is animated in chained
        windows

        (``inputs.video.windows`` says how many; ``progress.window`` which one runs).


        Parameters come as a ``params`` JSON object and/or one form field per parameter.
        The upload is

        refused before anything is queued when it is too big (413), not a format we
        read (415) or

        invalid (422); 503 with ``Retry-After`` when the queue is full or unreachable.'
      operationId: animate_animate_post
      security:
      - APIKeyHeader: []
      - {}
      parameters:
      - name: Idempotency-Key
        in: header
        required: false
        schema:
          anyOf:
          - type: string
            minLength: 1
            maxLength: 200
          - type: 'null'
          description: 'Same key and same request: the same job; same key, other request:
            422.'
          title: Idempotency-Key
        description: 'Same key and same request: the same job; same key, other request:
          422.'
      responses:
        '202':
          description: 'Accepted: the job resource'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
          headers:
            Location:
              description: URL of the job
              schema:
                type: string
        '400':
          description: Malformed request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: Missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '413':
          description: Payload too large
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '415':
          description: Unsupported media type
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Invalid input
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Queue unavailable or full (see Retry-After)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
      requestBody:
        required: true
        content:
          multipart/form-data:
            schema:
              type: object
              required:
              - mesh
              - video
              properties:
                mesh:
                  type: string
                  format: binary
                  description: 'The static mesh: GLB, or glTF with embedded buffers.'
                video:
                  type: string
                  format: binary
                  description: 'The motion: MP4/MOV, WebM/MKV or GIF; or a still image
                    (PNG, JPEG, WebP, AVIF) to pose the mesh like (sniffed, not by
                    name).'
                params:
                  type: string
                  description: AnimateParams as a JSON object (alternative to the
                    fields).
                preset:
                  default: small
                  description: 'Model preset: the bundled CPU model or the paper''s.'
                  enum:
                  - small
                  - official
                  type: string
                steps:
                  maximum: 256
                  minimum: 2
                  type: integer
                  description: 'Sampler grid points; default: the preset''s.'
                cfg_scale:
                  maximum: 20.0
                  minimum: 0.0
                  type: number
                  description: 'Classifier-free guidance; default: preset''s.'
                seed:
                  default: 0
                  description: 'Seed of every random draw: same seed, same result.'
                  maximum: 2147483647
                  minimum: 0
                  type: integer
                start:
                  default: 0.0
                  description: Start time in the video, seconds.
                  maximum: 3600.0
                  minimum: 0.0
                  type: number
                span:
                  exclusiveMinimum: 0.0
                  maximum: 3600.0
                  type: number
                  description: 'Resample this many seconds into the model''s T frames:
                    one window (default: every frame).'
                windows:
                  default: auto
                  description: 'auto: every frame from start at the video''s own rate,
                    in chained windows of T frames when there are more than T; single:
                    one window, the first T frames (or span resampled into T).'
                  enum:
                  - auto
                  - single
                  type: string
                overlap:
                  maximum: 128
                  minimum: 1
                  type: integer
                  description: 'Frames shared by consecutive windows, cross-faded
                    (at most T/2; default T/4: 16 for T = 64).'
                max_frames:
                  maximum: 3600
                  minimum: 1
                  type: integer
                  description: 'Animate at most this many video frames (default: all;
                    not with span).'
                transition:
                  default: 1.0
                  description: 'Image input (pose retargeting): seconds the animation
                    takes from the mesh''s pose to the image''s.'
                  maximum: 10.0
                  minimum: 0.0
                  type: number
                segmentation:
                  default: auto
                  description: How the subject is separated from the background.
                  enum:
                  - auto
                  - alpha
                  - threshold
                  - chroma
                  type: string
                chroma:
                  type: string
                  pattern: ^\d{1,3},\d{1,3},\d{1,3}$
                  description: Background colour for segmentation=chroma (RGB).
                view:
                  default: 0.0
                  description: 'Camera yaw around the subject in degrees: 0 front,
                    90 its left side.'
                  maximum: 360.0
                  minimum: -360.0
                  type: number
                device:
                  default: cpu
                  description: Where the model runs.
                  enum:
                  - cpu
                  - cuda
                  - auto
                  type: string
                quantize:
                  default: float32
                  description: Encoding of the morph targets.
                  enum:
                  - float32
                  - int16
                  type: string
                preview:
                  default: true
                  description: Render the preview MP4.
                  type: boolean
                refine:
                  default: 'off'
                  description: Test-time silhouette refinement of the model's output
                    (docs/refine.md).
                  enum:
                  - 'off'
                  - fast
                  - full
                  type: string
                refine_start:
                  default: auto
                  description: 'Refine from the model''s output, the static mesh,
                    or whichever fits the video better (refine=full on one window:
                    track); track: from the static mesh, tracked outwards in time
                    from the frame it fits (about 2x the time of fast).'
                  enum:
                  - auto
                  - model
                  - static
                  - track
                  type: string
              additionalProperties: false
  /jobs/{job_id}:
    get:
      tags:
      - jobs
      summary: Read a job
      description: Status, progress, timings, error and output links of a job.
      operationId: get_job_jobs__job_id__get
      security:
      - APIKeyHeader: []
      - {}
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: The job id from POST /animate.
          title: Job Id
        description: The job id from POST /animate.
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
          headers:
            Retry-After:
              description: Poll again after (s), while not finished
              schema:
                type: integer
        '401':
          description: Missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '410':
          description: Expired
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Invalid input
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Queue unavailable or full (see Retry-After)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
    delete:
      tags:
      - jobs
      summary: Cancel a job
      description: 'Queued: never starts; running: stops at its next stage boundary;
        finished: unchanged.'
      operationId: cancel_job_jobs__job_id__delete
      security:
      - APIKeyHeader: []
      - {}
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: The job id from POST /animate.
          title: Job Id
        description: The job id from POST /animate.
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '401':
          description: Missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '410':
          description: Expired
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Invalid input
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Queue unavailable or full (see Retry-After)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /jobs/{job_id}/animation.glb:
    get:
      tags:
      - jobs
      summary: Download the animated GLB
      description: The animated mesh (morph targets keyed at the video's frame times);
        409 before the job succeeded.
      operationId: animation_jobs__job_id__animation_glb_get
      security:
      - APIKeyHeader: []
      - {}
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: The job id from POST /animate.
          title: Job Id
        description: The job id from POST /animate.
      responses:
        '200':
          description: The file (Range requests answered with 206)
          content:
            model/gltf-binary:
              schema:
                type: string
                format: binary
        '206':
          description: Part of the file
          content:
            model/gltf-binary:
              schema:
                type: string
                format: binary
        '400':
          description: Malformed request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: Missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Not finished
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '410':
          description: Expired
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '416':
          description: Range not satisfiable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Invalid input
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Queue unavailable or full (see Retry-After)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /jobs/{job_id}/posed.glb:
    get:
      tags:
      - jobs
      summary: Download the posed GLB (image inputs)
      description: The mesh in the image's pose, static; 404 (``output_not_found``)
        for a job whose input was a video.
      operationId: posed_jobs__job_id__posed_glb_get
      security:
      - APIKeyHeader: []
      - {}
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: The job id from POST /animate.
          title: Job Id
        description: The job id from POST /animate.
      responses:
        '200':
          description: The file (Range requests answered with 206)
          content:
            model/gltf-binary:
              schema:
                type: string
                format: binary
        '206':
          description: Part of the file
          content:
            model/gltf-binary:
              schema:
                type: string
                format: binary
        '400':
          description: Malformed request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: Missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Not finished
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '410':
          description: Expired
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '416':
          description: Range not satisfiable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Invalid input
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Queue unavailable or full (see Retry-After)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /jobs/{job_id}/preview.mp4:
    get:
      tags:
      - jobs
      summary: Download the preview video
      description: Input frames beside the rendered result; 404 when the job ran with
        ``preview=false``.
      operationId: preview_jobs__job_id__preview_mp4_get
      security:
      - APIKeyHeader: []
      - {}
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: The job id from POST /animate.
          title: Job Id
        description: The job id from POST /animate.
      responses:
        '200':
          description: The file (Range requests answered with 206)
          content:
            video/mp4:
              schema:
                type: string
                format: binary
        '206':
          description: Part of the file
          content:
            video/mp4:
              schema:
                type: string
                format: binary
        '400':
          description: Malformed request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: Missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Not finished
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '410':
          description: Expired
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '416':
          description: Range not satisfiable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Invalid input
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Queue unavailable or full (see Retry-After)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /jobs/{job_id}/report.json:
    get:
      tags:
      - jobs
      summary: Download the JSON report
      description: Figures of the result (silhouette IoU against the video, timings,
        warnings).
      operationId: report_jobs__job_id__report_json_get
      security:
      - APIKeyHeader: []
      - {}
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: The job id from POST /animate.
          title: Job Id
        description: The job id from POST /animate.
      responses:
        '200':
          description: The file (Range requests answered with 206)
          content:
            application/json:
              schema:
                type: object
        '206':
          description: Part of the file
          content:
            application/json:
              schema:
                type: object
        '400':
          description: Malformed request
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '401':
          description: Missing or wrong API key
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '404':
          description: Not found
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '409':
          description: Not finished
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '410':
          description: Expired
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '416':
          description: Range not satisfiable
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '422':
          description: Invalid input
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
        '503':
          description: Queue unavailable or full (see Retry-After)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /healthz:
    get:
      tags:
      - health
      summary: Healthz
      operationId: healthz_healthz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
  /readyz:
    get:
      tags:
      - health
      summary: Readyz
      description: Ready when Redis answers, storage is writable, a worker is alive
        and upload validation is up.
      operationId: readyz_readyz_get
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Ready'
        '503':
          description: Queue unavailable or full (see Retry-After)
          content:
            application/problem+json:
              schema:
                $ref: '#/components/schemas/Problem'
  /metrics:
    get:
      tags:
      - health
      summary: Metrics
      description: 'Prometheus metrics: requests, job outcomes, durations per stage,
        queue depth, workers.'
      operationId: metrics_metrics_get
      responses:
        '200':
          description: Prometheus text exposition format 0.0.4
          content:
            text/plain:
              schema:
                type: string
components:
  schemas:
    AnimateParams:
      properties:
        preset:
          type: string
          enum:
          - small
          - official
          title: Preset
          description: 'Model preset: the bundled CPU model or the paper''s.'
          default: small
        steps:
          anyOf:
          - type: integer
            maximum: 256.0
            minimum: 2.0
          - type: 'null'
          title: Steps
          description: 'Sampler grid points; default: the preset''s.'
        cfg_scale:
          anyOf:
          - type: number
            maximum: 20.0
            minimum: 0.0
          - type: 'null'
          title: Cfg Scale
          description: 'Classifier-free guidance; default: preset''s.'
        seed:
          type: integer
          maximum: 2147483647.0
          minimum: 0.0
          title: Seed
          description: 'Seed of every random draw: same seed, same result.'
          default: 0
        start:
          type: number
          maximum: 3600.0
          minimum: 0.0
          title: Start
          description: Start time in the video, seconds.
          default: 0.0
        span:
          anyOf:
          - type: number
            maximum: 3600.0
            exclusiveMinimum: 0.0
          - type: 'null'
          title: Span
          description: 'Resample this many seconds into the model''s T frames: one
            window (default: every frame).'
        windows:
          type: string
          enum:
          - auto
          - single
          title: Windows
          description: 'auto: every frame from start at the video''s own rate, in
            chained windows of T frames when there are more than T; single: one window,
            the first T frames (or span resampled into T).'
          default: auto
        overlap:
          anyOf:
          - type: integer
            maximum: 128.0
            minimum: 1.0
          - type: 'null'
          title: Overlap
          description: 'Frames shared by consecutive windows, cross-faded (at most
            T/2; default T/4: 16 for T = 64).'
        max_frames:
          anyOf:
          - type: integer
            maximum: 3600.0
            minimum: 1.0
          - type: 'null'
          title: Max Frames
          description: 'Animate at most this many video frames (default: all; not
            with span).'
        transition:
          type: number
          maximum: 10.0
          minimum: 0.0
          title: Transition
          description: 'Image input (pose retargeting): seconds the animation takes
            from the mesh''s pose to the image''s.'
          default: 1.0
        segmentation:
          type: string
          enum:
          - auto
          - alpha
          - threshold
          - chroma
          title: Segmentation
          description: How the subject is separated from the background.
          default: auto
        chroma:
          anyOf:
          - prefixItems:
            - type: integer
            - type: integer
            - type: integer
            type: array
            maxItems: 3
            minItems: 3
          - type: 'null'
          title: Chroma
          description: Background colour for segmentation=chroma (RGB).
        view:
          type: number
          maximum: 360.0
          minimum: -360.0
          title: View
          description: 'Camera yaw around the subject in degrees: 0 front, 90 its
            left side.'
          default: 0.0
        device:
          type: string
          enum:
          - cpu
          - cuda
          - auto
          title: Device
          description: Where the model runs.
          default: cpu
        quantize:
          type: string
          enum:
          - float32
          - int16
          title: Quantize
          description: Encoding of the morph targets.
          default: float32
        preview:
          type: boolean
          title: Preview
          description: Render the preview MP4.
          default: true
        refine:
          type: string
          enum:
          - 'off'
          - fast
          - full
          title: Refine
          description: Test-time silhouette refinement of the model's output (docs/refine.md).
          default: 'off'
        refine_start:
          type: string
          enum:
          - auto
          - model
          - static
          - track
          title: Refine Start
          description: 'Refine from the model''s output, the static mesh, or whichever
            fits the video better (refine=full on one window: track); track: from
            the static mesh, tracked outwards in time from the frame it fits (about
            2x the time of fast).'
          default: auto
      additionalProperties: false
      type: object
      title: AnimateParams
      description: What a user may choose for one animation job; every field has a
        safe default.
    Health:
      properties:
        status:
          type: string
          title: Status
          default: ok
        version:
          type: string
          title: Version
      type: object
      required:
      - version
      title: Health
      description: The API answers.
    InputFile:
      properties:
        bytes:
          type: integer
          title: Bytes
        sha256:
          type: string
          title: Sha256
        format:
          type: string
          title: Format
      additionalProperties: true
      type: object
      required:
      - bytes
      - sha256
      - format
      title: InputFile
    Inputs:
      properties:
        mesh:
          $ref: '#/components/schemas/InputFile'
        video:
          $ref: '#/components/schemas/InputFile'
      type: object
      required:
      - mesh
      - video
      title: Inputs
      description: What was uploaded, as validated.
    Job:
      properties:
        id:
          type: string
          title: Id
        status:
          type: string
          enum:
          - queued
          - running
          - succeeded
          - failed
          - canceled
          title: Status
        progress:
          $ref: '#/components/schemas/Progress'
        queue_position:
          anyOf:
          - type: integer
          - type: 'null'
          title: Queue Position
          description: 0-based position while queued.
        created_at:
          type: string
          title: Created At
        started_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Started At
        completed_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Completed At
        expires_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Expires At
          description: When the results (and this record) go away.
        params:
          $ref: '#/components/schemas/AnimateParams'
        inputs:
          $ref: '#/components/schemas/Inputs'
        error:
          anyOf:
          - $ref: '#/components/schemas/JobError'
          - type: 'null'
        outputs:
          anyOf:
          - $ref: '#/components/schemas/Outputs'
          - type: 'null'
        metrics:
          $ref: '#/components/schemas/Metrics'
        urls:
          $ref: '#/components/schemas/Links'
      type: object
      required:
      - id
      - status
      - progress
      - created_at
      - params
      - inputs
      - metrics
      - urls
      title: Job
      description: An animation job (Replicate-shaped).
    JobError:
      properties:
        code:
          type: string
          title: Code
          description: invalid_mesh, invalid_video, no_foreground, timeout, worker_lost,
            canceled, …
        reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Reason
        message:
          anyOf:
          - type: string
          - type: 'null'
          title: Message
      type: object
      required:
      - code
      title: JobError
      description: Why a job failed or was canceled (the same codes as problem documents).
    Links:
      properties:
        get:
          type: string
          title: Get
        cancel:
          type: string
          title: Cancel
      type: object
      required:
      - get
      - cancel
      title: Links
    Metrics:
      properties:
        attempts:
          type: integer
          title: Attempts
          default: 0
        queue_time_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Queue Time S
        run_time_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Run Time S
        compute_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Compute S
        job_overhead_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Job Overhead S
        stages_s:
          additionalProperties:
            type: number
          type: object
          title: Stages S
      additionalProperties: true
      type: object
      title: Metrics
      description: Timings of the job (seconds).
    Outputs:
      properties:
        animation:
          type: string
          title: Animation
          description: URL of the animated GLB.
        posed:
          anyOf:
          - type: string
          - type: 'null'
          title: Posed
          description: URL of the static posed GLB (image inputs; else null).
        preview:
          anyOf:
          - type: string
          - type: 'null'
          title: Preview
          description: URL of the preview MP4 (null when not rendered).
        report:
          type: string
          title: Report
          description: URL of the JSON report.
      type: object
      required:
      - animation
      - report
      title: Outputs
      description: Where the results are (present once the job succeeded).
    Progress:
      properties:
        stage:
          type: string
          title: Stage
          description: queued, a pipeline stage (load_mesh … report), or done.
        fraction:
          type: number
          maximum: 1.0
          minimum: 0.0
          title: Fraction
        window:
          anyOf:
          - type: integer
            minimum: 1.0
          - type: 'null'
          title: Window
          description: The window running (1-based), once the job has started.
        windows:
          anyOf:
          - type: integer
            minimum: 1.0
          - type: 'null'
          title: Windows
          description: Windows of the job (chained windows of a long video).
        updated_at:
          anyOf:
          - type: string
          - type: 'null'
          title: Updated At
      type: object
      required:
      - stage
      - fraction
      title: Progress
      description: 'Where the job is: a pipeline stage and the overall fraction done.'
    Ready:
      properties:
        status:
          type: string
          const: ready
          title: Status
        checks:
          additionalProperties: true
          type: object
          title: Checks
      type: object
      required:
      - status
      - checks
      title: Ready
      description: 'Readiness: every dependency the API needs to accept and run jobs.'
    Problem:
      additionalProperties: true
      description: An RFC 9457 problem document with our stable ``code`` and finer
        ``reason``.
      properties:
        type:
          description: 'A URI naming the problem type: urn:rdmesh:error:<code>.'
          title: Type
          type: string
        title:
          title: Title
          type: string
        status:
          title: Status
          type: integer
        detail:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Detail
        instance:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          title: Instance
        code:
          description: Stable machine-readable code (docs/errors.md).
          title: Code
          type: string
        reason:
          anyOf:
          - type: string
          - type: 'null'
          default: null
          description: Finer stable reason within the code.
          title: Reason
      required:
      - type
      - title
      - status
      - code
      title: Problem
      type: object
  securitySchemes:
    APIKeyHeader:
      type: apiKey
      description: Needed when the server has API keys.
      in: header
      name: X-API-Key
