$schema: "https://json-schema.org/draft/2020-12/schema"
description: Configuration of the video-to-novel-views workflow (workflow/config.yaml).
type: object
# Every object closes itself with additionalProperties: false, so an unknown key fails by name.
# A scene override (`scenes: {lego: {...}}`) accepts the same keys as the top level.
$defs:
  positive_int: {type: integer, minimum: 1}
  positive_number: {type: number, exclusiveMinimum: 0}
  image2d_variant:
    type: object
    additionalProperties: false
    properties:
      pe_freqs: {type: integer, minimum: 0, maximum: 32}
      include_input: {type: boolean}
      hidden: {type: integer, minimum: 0, maximum: 32}
      width: {type: integer, minimum: 1, maximum: 4096}
      activation: {type: string, enum: [relu, siren, garf]}
      siren_w0: {$ref: "#/$defs/positive_number"}
      garf_sigma: {$ref: "#/$defs/positive_number"}
      lr: {$ref: "#/$defs/positive_number"}
      lr_final: {$ref: "#/$defs/positive_number"}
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
      model: {type: string, enum: [nerf, tensorf]}
      downscale: {type: integer, minimum: 1, maximum: 64}
      background: {type: string, enum: [white, black]}
      near: {type: number, minimum: 0}
      far: {$ref: "#/$defs/positive_number"}
      train:
        type: object
        additionalProperties: false
        properties:
          iterations:
            oneOf:
              - {type: "null"}
              - {type: integer, minimum: 0}
          batch_rays:
            oneOf:
              - {const: auto}
              - {$ref: "#/$defs/positive_int"}
          lr: {$ref: "#/$defs/positive_number"}
          lr_final: {$ref: "#/$defs/positive_number"}
          samples: {type: integer, minimum: 2, maximum: 4096}
          depth_weight: {type: number, minimum: 0}
          depth_rays: {$ref: "#/$defs/positive_int"}
          depth_margin: {type: number, minimum: 0, exclusiveMaximum: 1}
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
          iterations: {type: integer, minimum: 0}
          depth: {type: integer, minimum: 2, maximum: 32}
          width: {type: integer, minimum: 8, maximum: 4096}
          skip: {type: integer, minimum: 0}
          pe_freqs: {type: integer, minimum: 0, maximum: 32}
          include_input: {type: boolean}
          view_dependence: {type: boolean}
          dir_freqs: {type: integer, minimum: 0, maximum: 16}
          fine_samples: {type: integer, minimum: 0, maximum: 4096}
          activation: {type: string, enum: [relu, siren, garf]}
          siren_w0: {$ref: "#/$defs/positive_number"}
          garf_sigma: {$ref: "#/$defs/positive_number"}
          occupancy: {type: boolean}
          occupancy_aabb:
            oneOf:
              - {type: "null"}
              - type: array
                minItems: 2
                maxItems: 2
                items: {type: array, minItems: 3, maxItems: 3, items: {type: number}}
          occupancy_resolution: {type: integer, minimum: 2, maximum: 512}
          occupancy_step: {type: number, exclusiveMinimum: 0, maximum: 1}
          occupancy_steps: {type: array, items: {$ref: "#/$defs/positive_int"}, uniqueItems: true}
          occupancy_every: {type: integer, minimum: 0}
          occupancy_threshold: {type: number, minimum: 0, exclusiveMaximum: 1}
          occupancy_early_stop: {type: number, minimum: 0, exclusiveMaximum: 1}
      tensorf:
        type: object
        additionalProperties: false
        properties:
          iterations: {type: integer, minimum: 0}
          init_voxels: {type: integer, minimum: 8, maximum: 1000000000}
          final_voxels: {type: integer, minimum: 8, maximum: 1000000000}
          upsample_steps: {type: array, items: {$ref: "#/$defs/positive_int"}, uniqueItems: true}
          mask_steps: {type: array, items: {$ref: "#/$defs/positive_int"}, uniqueItems: true}
          shrink: {type: boolean}
          density_rank: {type: integer, minimum: 1, maximum: 512}
          app_rank: {type: integer, minimum: 1, maximum: 512}
          app_dim: {type: integer, minimum: 1, maximum: 512}
          feat_pe: {type: integer, minimum: 0, maximum: 16}
          view_pe: {type: integer, minimum: 0, maximum: 16}
          mlp_width: {type: integer, minimum: 1, maximum: 4096}
          decoder: {type: string, enum: [mlp, sh]}
          density_shift: {type: number, minimum: -100, maximum: 100}
          density_scale: {$ref: "#/$defs/positive_number"}
          step_ratio: {type: number, exclusiveMinimum: 0, maximum: 10}
          early_stop: {type: number, minimum: 0, exclusiveMaximum: 1}
          weight_threshold: {type: number, minimum: 0, exclusiveMaximum: 1}
          faint_steps:
            oneOf:
              - {type: string, enum: [auto]}
              - {type: integer, minimum: 0}
          mask_threshold: {type: number, minimum: 0, exclusiveMaximum: 1}
          grid_lr: {$ref: "#/$defs/positive_number"}
          network_lr: {$ref: "#/$defs/positive_number"}
          lr_decay: {type: number, exclusiveMinimum: 0, maximum: 1}
          l1_weight: {type: number, minimum: 0}
          l1_weight_masked: {type: number, minimum: 0}
          march_block: {type: integer, minimum: 1, maximum: 65536}
          unbounded:
            oneOf:
              - {type: string, enum: [auto]}
              - {type: boolean}
          appearance_dim:
            oneOf:
              - {type: string, enum: [auto]}
              - {type: integer, minimum: 0, maximum: 256}
          distortion_weight:
            oneOf:
              - {type: string, enum: [auto]}
              - {type: number, minimum: 0}
          tv_weight:
            oneOf:
              - {type: string, enum: [auto]}
              - {type: number, minimum: 0}
          random_background:
            oneOf:
              - {type: string, enum: [auto]}
              - {type: boolean}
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
          video_scale:
            oneOf:
              - {type: string, enum: [auto]}
              - {type: number, exclusiveMinimum: 0, maximum: 8}
          video_elevation_deg: {type: number, minimum: -90, maximum: 90}
          path: {type: string, minLength: 1}
      export:
        type: object
        additionalProperties: false
        properties:
          resolution: {type: integer, minimum: 8, maximum: 2048}
          density_threshold:
            oneOf:
              - {type: string, enum: [auto]}
              - {type: number, exclusiveMinimum: 0}
          point_stride: {$ref: "#/$defs/positive_int"}
          min_opacity: {type: number, minimum: 0, maximum: 1}
      frames:
        type: object
        additionalProperties: false
        properties:
          target: {type: integer, minimum: 2, maximum: 100000}
          max_side: {type: integer, minimum: 32, maximum: 16384}
          blur_ratio: {type: number, minimum: 0, maximum: 1}
          blur_neighbours: {type: integer, minimum: 1, maximum: 100}
          min_frames:
            oneOf:
              - {type: integer, minimum: 2}
              - {type: string, enum: [auto]}
      sfm:
        type: object
        additionalProperties: false
        properties:
          camera_model: {type: string, enum: [auto, SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, FULL_OPENCV]}
          matcher: {type: string, enum: [auto, sequential, exhaustive]}
          sequential_overlap: {type: integer, minimum: 1, maximum: 1000}
          quadratic_overlap: {type: boolean}
          loop_detection: {type: boolean}
          vocab_tree_path:
            oneOf:
              - {type: "null"}
              - {type: string, minLength: 1}
          mapper: {type: string, enum: [auto, incremental, global]}
          max_num_features: {type: integer, minimum: 64, maximum: 65536}
          first_octave:
            oneOf:
              - {type: integer, minimum: -1, maximum: 4}
              - {type: string, enum: [auto]}
          attempts: {type: integer, minimum: 1, maximum: 6}
          good_ratio:
            oneOf:
              - {type: number, exclusiveMinimum: 0, maximum: 1}
              - {type: string, enum: [auto]}
          min_registered_ratio: {type: number, exclusiveMinimum: 0, maximum: 1}
          threads: {type: integer, minimum: -1, not: {const: 0}}
          seed: {type: integer, minimum: 0}
          verbose: {type: boolean}
      transforms:
        type: object
        additionalProperties: false
        properties:
          test_every: {type: integer, minimum: 2}
          center: {type: string, enum: [focus, poses]}
          radius: {$ref: "#/$defs/positive_number"}
          depth_percentiles: &percentile_pair
            type: array
            minItems: 2
            maxItems: 2
            items: {type: number, minimum: 0, maximum: 100}
          depth_padding: {type: number, minimum: 0, exclusiveMaximum: 1}
          aabb_percentiles: *percentile_pair
          aabb_padding: {type: number, minimum: 0, maximum: 10}
      demo:
        type: object
        additionalProperties: false
        properties:
          frames: {type: integer, minimum: 2, maximum: 100000}
          width: {type: integer, minimum: 16, maximum: 8192, multipleOf: 2}
          height: {type: integer, minimum: 16, maximum: 8192, multipleOf: 2}
          fps: {$ref: "#/$defs/positive_number"}
          fov_x_deg: {type: number, exclusiveMinimum: 0, exclusiveMaximum: 180}
          radius: {type: number, minimum: 2.5, maximum: 100}
          elevation_deg: {type: number, minimum: 5, maximum: 85}
          wobble_deg: {type: number, minimum: 0, maximum: 30}
          shake: {type: number, minimum: 0, maximum: 0.3}
          roll_deg: {type: number, minimum: 0, maximum: 30}
          room: {type: boolean}
          k1: {type: number, minimum: -0.5, maximum: 0.5}
          k2: {type: number, minimum: -0.5, maximum: 0.5}
          exposure_stops: {type: number, minimum: 0, maximum: 2}
          white_balance: {type: number, minimum: 0, maximum: 0.5}
          crf: {type: integer, minimum: 0, maximum: 51}
          seed: {type: integer, minimum: 0}
      image2d:
        type: object
        additionalProperties: false
        properties:
          size: {type: integer, minimum: 8, maximum: 4096}
          iterations: {type: integer, minimum: 1}
          batch: {$ref: "#/$defs/positive_int"}
          log_every: {$ref: "#/$defs/positive_int"}
          defaults: {$ref: "#/$defs/image2d_variant"}
          variants:
            type: object
            minProperties: 1
            propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
            additionalProperties: {$ref: "#/$defs/image2d_variant"}
      ablation:
        type: object
        additionalProperties: false
        properties:
          iterations: {$ref: "#/$defs/positive_int"}
          time_budget_s:
            oneOf:
              - {type: "null"}
              - {$ref: "#/$defs/positive_number"}
          downscale: {type: integer, minimum: 1, maximum: 64}
          evaluate_every: {$ref: "#/$defs/positive_int"}
          variants:
            type: object
            minProperties: 1
            propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
            # a variant is a partial set of the same settings, merged over the scene's
            additionalProperties:
              $ref: "#/$defs/settings"
              not:
                anyOf: [{required: [scenes]}, {required: [ablation]}]
      scenes:
        type: object
        propertyNames: {pattern: "^[A-Za-z0-9_-]+$"}
        # Each scene takes the settings its rules read: only `lego` the Lego source keys (rule
        # prepare_lego) and no capture sections (Lego has no capture stages), only `demo` the demo
        # video's; none `image2d` (2D fits are no scene) or `scenes`. A key no rule would read for
        # the scene is refused by name, not ignored.
        properties:
          lego:
            $ref: "#/$defs/settings"
            propertyNames: {not: {enum: [scenes, image2d, demo, frames, sfm, transforms]}}
          demo:
            $ref: "#/$defs/settings"
            propertyNames: {not: {enum: [scenes, image2d, lego_source, lego_sha256, resolution]}}
        additionalProperties:
          $ref: "#/$defs/settings"
          propertyNames: {not: {enum: [scenes, image2d, demo, lego_source, lego_sha256, resolution]}}
$ref: "#/$defs/settings"
