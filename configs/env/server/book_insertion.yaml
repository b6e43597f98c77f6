sim:
  type: gym
  task: book_insertion
  fps: 10
  control_mode: delta
  semantics: lift-delta-v1
  state_names:
  - x
  - y
  - z
  - roll
  - pitch
  - yaw
  - gripper_opening
  - fx
  - fy
  - fz
  - tx
  - ty
  - tz
  action_names:
  - dx
  - dy
  - dz
  - droll
  - dpitch
  - dyaw
  - gripper
  kwargs:
    gym_id: lerobot_lift/BookInsertion-v0
    gym_kwargs:
      image_size: 64
      cameras:
      - wrist
      obs_type: pixels_agent_pos
      render_mode: rgb_array
      render_size: 256
      wrench_noise_std: 0.05
      safety_wrench_threshold: 40.0
      blue_towel: false
      alt_tablecloth: false
      purple_light: false
      grey_book: false
      embodiment: robot
      wrench_stream: false
      max_episode_steps: 1200
      state_with_wrench: true
    disable_env_checker: true
    instruction: insert the book into the shelf slot
  robot_type: lift_sim
deployment: lift
zenoh:
  listen_endpoints:
  - tcp/127.0.0.1:7448
