// How long a frame takes until the GPU has finished it. WebGL calls return as soon as they are
// queued, so the CPU time to submit a frame is not its frame time: under SwiftShader a frame that
// submits in 1.4 ms takes seconds. Where the browser has EXT_disjoint_timer_query_webgl2, a
// TIME_ELAPSED query around each frame reads the GPU's own time ("timer query"; results arrive a
// few frames later). Elsewhere every `every`-th frame ends with a 1-pixel readback, which returns
// only once the GPU has done everything queued before it; the time from the frame's start to then
// is that frame's time ("readback every N frames"; the other frames are not stalled).

export class FrameTimer {
  /**
   * @param {WebGL2RenderingContext} gl
   * @param {{every?: number, keep?: number, useQuery?: boolean}} opts  readback period, number of
   *   measurements averaged, whether to use the timer query where the browser has it
   */
  constructor(gl, { every = 30, keep = 8, useQuery = true } = {}) {
    this.gl = gl;
    this.every = every;
    this.keep = keep;
    this.ext = useQuery ? gl.getExtension('EXT_disjoint_timer_query_webgl2') : null;
    this.pending = [];   // timer queries not yet read
    this.active = null;
    this.samples = [];   // measured ms, newest last
    this.frames = 0;
  }

  /** 'timer query' or 'readback every N frames': how `ms` is measured (the HUD's label). */
  get method() {
    return this.ext ? 'timer query' : `readback every ${this.every} frames`;
  }

  /** Mean of the last `keep` measurements (ms), or null before the first. */
  get ms() {
    if (!this.samples.length) return null;
    return this.samples.reduce((a, b) => a + b, 0) / this.samples.length;
  }

  /** Call before the frame's first GL call. */
  begin() {
    this.poll();
    if (this.ext && !this.active) {
      this.active = this.gl.createQuery();
      this.gl.beginQuery(this.ext.TIME_ELAPSED_EXT, this.active);
    }
  }

  /** Call after the frame's last GL call; `t0` is performance.now() at its start, `readback()`
   * forces completion (a 1-pixel readPixels). Returns the frame's measured ms when it was measured now. */
  end(t0, readback) {
    this.frames++;
    if (this.ext) {
      if (this.active) {
        this.gl.endQuery(this.ext.TIME_ELAPSED_EXT);
        this.pending.push(this.active);
        this.active = null;
      }
      return null;
    }
    if (this.frames % this.every !== 1 && this.every > 1) return null;
    readback();
    const ms = performance.now() - t0;
    this._push(ms);
    return ms;
  }

  /** Read the timer queries whose results have arrived (a disjoint event voids them). */
  poll() {
    if (!this.ext) return;
    const gl = this.gl;
    const disjoint = gl.getParameter(this.ext.GPU_DISJOINT_EXT);
    while (this.pending.length) {
      const q = this.pending[0];
      if (!gl.getQueryParameter(q, gl.QUERY_RESULT_AVAILABLE)) break;
      this.pending.shift();
      if (!disjoint) this._push(gl.getQueryParameter(q, gl.QUERY_RESULT) / 1e6);
      gl.deleteQuery(q);
    }
  }

  _push(ms) {
    this.samples.push(ms);
    if (this.samples.length > this.keep) this.samples.shift();
  }
}
