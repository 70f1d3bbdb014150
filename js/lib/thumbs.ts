// Thumbnails on demand: ask the kernel for the JPEG bytes of some image ids (custom message), keep an
// object URL per id.  The Python side caches the files in PROJECT/thumbnails/, so each is made once.
import type { AnyModel } from "@anywidget/types";
import { jpegUrl } from "./dom";

type Pending = { resolve: (url: string | null) => void }[];

export class ThumbClient {
  private urls = new Map<number, string | null>();
  private pending = new Map<number, Pending>();
  private queue = new Set<number>();
  private timer: number | null = null;
  private model: AnyModel;

  constructor(model: AnyModel) {
    this.model = model;
    model.on("msg:custom", (msg: any, buffers: DataView[]) => this.onMessage(msg, buffers));
  }

  /** Object URL of the thumbnail of `id`, or null when the image cannot be read. */
  get(id: number): Promise<string | null> {
    if (this.urls.has(id)) return Promise.resolve(this.urls.get(id) ?? null);
    return new Promise((resolve) => {
      const list = this.pending.get(id);
      if (list) list.push({ resolve });
      else {
        this.pending.set(id, [{ resolve }]);
        this.queue.add(id);
        // batch the requests of one frame (a page of the grid asks for dozens at once)
        if (this.timer === null) this.timer = window.setTimeout(() => this.flush(), 0);
      }
    });
  }

  private flush(): void {
    this.timer = null;
    const ids = [...this.queue];
    this.queue.clear();
    for (let i = 0; i < ids.length; i += 64) {
      this.model.send({ type: "thumbnails", ids: ids.slice(i, i + 64) });
    }
  }

  private onMessage(msg: any, buffers: DataView[]): void {
    if (!msg || msg.type !== "thumbnails") return;
    const ids: number[] = msg.ids ?? [];
    const has: boolean[] = msg.has ?? [];
    let b = 0;
    ids.forEach((id, k) => {
      const url = has[k] ? jpegUrl(buffers[b++]) : null;
      this.urls.set(id, url);
      for (const p of this.pending.get(id) ?? []) p.resolve(url);
      this.pending.delete(id);
    });
  }

  dispose(): void {
    for (const url of this.urls.values()) if (url) URL.revokeObjectURL(url);
    this.urls.clear();
  }
}
