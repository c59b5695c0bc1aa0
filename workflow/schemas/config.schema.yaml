$schema: "https://json-schema.org/draft/2020-12/schema"
description: Configuration of the video-to-novel-views workflow (workflow/config.yaml).
type: object
# Every object closes itself with additionalProperties: false, so an unknown key fails by name.
# A scene override (`scenes: {lego: {...}}`) accepts the same keys as the top level.
$defs:
  positive_int: {type: integer, minimum: 1}
  positive_number: {type: number, exclusiveMinimum: 0}
  settings:
    # Everything a scene may override; `scenes` entries are checked against this too.
    type: object
    additionalProperties: false
    properties:
      lego_source: {type: string, minLength: 1}
      lego_sha256:
        oneOf:
          - {type: "null"}
          - {type: string, pattern: "^[0-9a-fA-F]{64}$"}
      resolution: {type: integer, minimum: 8, maximum: 4096}
      seed: {type: integer, minimum: 0}
      device: {type: string, enum: [auto, cpu, cuda]}
      model: {type: string, enum: [nerf]}
      downscale: {type: integer, minimum: 1, maximum: 64}
      background: {type: string, enum: [white, black]}
      near: {type: number, minimum: 0}
      far: {$ref: "#/$defs/positive_number"}
      train:
        type: object
        additionalProperties: false
        properties:
          iterations: {type: integer, minimum: 0}
          batch_rays: {$ref: "#/$defs/positive_int"}
          lr: {$ref: "#/$defs/positive_number"}
          lr_final: {$ref: "#/$defs/positive_number"}
          samples: {type: integer, minimum: 2, maximum: 4096}
          checkpoint_every: {$ref: "#/$defs/positive_int"}
          log_every: {$ref: "#/$defs/positive_int"}
          time_budget_s:
            oneOf:
              - {type: "null"}
              - {$ref: "#/$defs/positive_number"}
      nerf:
        type: object
        additionalProperties: false
        properties:
          depth: {type: integer, minimum: 2, maximum: 32}
          width: {type: integer, minimum: 8, maximum: 4096}
          skip: {type: integer, minimum: 0}
          pe_freqs: {type: integer, minimum: 0, maximum: 32}
          include_input: {type: boolean}
      evaluate:
        type: object
        additionalProperties: false
        properties:
          every: {$ref: "#/$defs/positive_int"}
          chunk: {$ref: "#/$defs/positive_int"}
          samples: {type: integer, minimum: 2, maximum: 4096}
          ssim: {type: boolean}
          video_frames: {type: integer, minimum: 0, maximum: 10000}
          video_fps: {$ref: "#/$defs/positive_int"}
          video_elevation_deg: {type: number, minimum: -90, maximum: 90}
      scenes:
        type: object
        propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
        additionalProperties:
          $ref: "#/$defs/settings"
          not: {required: [scenes]}
$ref: "#/$defs/settings"
