"""Throughput benchmark of td3 against Stable-Baselines3 TD3 and SBX TD3, and against the machine.

The parts of ``benchmarks/bench.py``, one module a job (run that script, not this package):

- ``settings``: the training settings every library runs with, and the peers.
- ``clock``: timing the learning phase from the env's side (``StepClock``, ``file_barrier``, ``window``).
- ``workers``: the runs that each get a subprocess of their own (td3, the peers, the replay buffer's RSS).
- ``limit``: the measurements run in the main process: env alone, td3's update-only rate, the machine
  limit from the update's matmuls.
- ``machine``: the CPU, memory, load and library versions the figures were taken with.
- ``report``: the command line, the training rounds, the parallel seeds, the table and the JSON.

Every figure comes from one invocation; each training run is its own subprocess (a fresh Python,
nothing shared between libraries, its own thread pools and peak RSS).

Method
------
1. Training throughput (env-steps/s of the learning phase), measured the same way for all three
   libraries. Each run is ``S + W + N`` env steps: ``S`` uniform-random steps (``--start-steps``;
   td3 ``start_steps``, SB3/SBX ``learning_starts``), then ``W`` warm-up learning steps
   (``--warmup``; these absorb the JIT compilation of td3's and SBX's update and acting functions),
   then the ``N`` measured steps (``--steps``). The training env is wrapped in ``StepClock``, a
   Gymnasium wrapper that records ``time.perf_counter()`` when its ``step()`` returns for the
   ``(S+W)``-th and the ``(S+W+N)``-th time. Between those two instants the learner ran exactly
   ``N`` whole iterations of its loop (act + exploration noise, env step, replay insert, one
   gradient update, its own logging), so the rate is ``N / (t2 - t1)``. The library is used
   unmodified through its public API (td3: ``td3.train`` with an env factory; SB3/SBX: ``learn``
   with the wrapped env). Evaluations, checkpoints, start-up and compilation fall outside the
   window: td3 evaluates at step 0 and at the end only (``eval_every`` > steps, one episode) and
   checkpoints only at the end. Settings are equal: 256-256 actor and critics, batch 256, one
   update per env step, policy delay 2, Adam 3e-4, replay 1e6, Gaussian exploration noise 0.1 (in
   [-1, 1] action units), target smoothing 0.2 clipped at 0.5, tau 0.005, gamma 0.99, CPU,
   seed 0. "env alone" is the same env stepped with random actions, the floor of every loop.
   On a shared machine the speed drifts over minutes, so the training runs go in ``--rounds``
   rounds (default 3), each running every library once, in an order rotated by one from the
   previous round. Each ratio is taken within a round (runs a minute apart) and the table shows
   the median over rounds with the range; a library's rate is its median over rounds.
   td3 also trains with ``update_every=K`` (``--update-every``, default 10): every K env steps, K
   updates in one call; ``--schedules`` picks ``overlap_updates`` on (``overlap``, the default:
   the env collects the next round while this one runs), off (``rounds``) or both. Same window,
   same number of updates per env step; with overlap one round may still run on the device when
   the window opens and one when it closes, so the count is exact to within K of N updates.
2. td3 update-only rate: ``jax.jit(TD3(config, obs_dim, act_dim).update, donate_argnums=0)``
   called ``--updates`` times on a fixed random batch already on the device, after warm-up; also
   with the batch as host numpy arrays (as the loop passes it, so one transfer per call), and as
   a ``lax.scan`` over ``--scan`` distinct device batches per call. Median of 3 repeats.
3. Machine limit: the matmul FLOPs of one update counted from the layer sizes, 2*m*k*n per
   (m x k) @ (k x n) product. Per update: target actor forward, two target critics forward, two
   critics forward + backward, and on every ``policy_delay``-th update the actor forward +
   backward through critic 1 (forward + backward of both). A backward is counted as two matmuls
   the size of the forward one (input gradient and weight gradient), i.e. 2x the forward FLOPs;
   this counts a few gradients XLA never computes (the critic's input gradient at its first
   layer, the critic's weight gradients in the actor step), so the count is a slight upper bound.
   Element-wise work (ReLU, tanh, Adam over ~0.3M parameters) is ignored. Every distinct matmul
   shape in that count is then timed alone, jitted, float32, in a ``fori_loop`` (so no dispatch
   cost), best of 5; the sum over the update's matmuls of count x time is the time a perfect
   implementation would need, ``1 / that`` the limit in updates/s, and td3's update-only rate and
   training rate are reported as fractions of it. The 256x256x256 rate alone is printed as the
   peak. XLA runs with its default threading here, as in (1) and (2).
4. ``--buffer-rss``: a subprocess allocates ``td3.agent.replay.ReplayBuffer(1_000_000, 105, 8)`` (Ant-v5
   sizes), writes random data into every row, then samples and runs 10 jitted updates; peak RSS is
   the process's ``VmHWM`` (``/proc/self/status``; ``ru_maxrss`` would include the parent's peak,
   which Linux carries across fork + exec), with ``VmRSS`` before and after filling for reference.
5. ``--seeds-parallel K``: K td3 training runs (seeds 0..K-1) as K processes started together,
   each pinned to its own core (``sched_setaffinity``) with
   ``XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"``, against one
   such process alone. The K windows start together: each process waits at the start of its
   window (a file barrier inside ``StepClock``) until all K have reached it, so start-up, compile
   and random-phase skew do not leak in. Aggregate seed-steps/s is ``K * N / (last window end -
   common start)``, which never overstates (the sum of the K rates is in the JSON).

Peers (stable-baselines3, sbx-rl, torch) are imported only inside their worker functions; without
them the script says ``pip install -e ".[bench]"`` and measures td3 alone."""
