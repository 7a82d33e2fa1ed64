openapi: 3.1.0
info:
  title: R-DMesh animation service
  description: Animate a static 3D mesh (GLB) to follow a monocular video. Jobs are
    queued and polled.
  version: 0.1.0
paths:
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
components:
  schemas:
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
