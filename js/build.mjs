// Bundle every top-level js/<name>.ts into ptl_widgets/static/<name>.js (one ES module per widget) and copy
// the one stylesheet js/lib/widgets.css to ptl_widgets/static/widgets.css (every widget's `_css`).
// New widgets need no edit here: drop js/<name>.ts and rebuild.  `--watch` rebuilds on change, which
// together with ANYWIDGET_HMR=1 gives hot reload in a running JupyterLab (see docs/widgets.md).
import { copyFileSync, mkdirSync, readdirSync, watch as watchFile } from "node:fs";
import { dirname, join, resolve } from "node:path";
import { fileURLToPath } from "node:url";
import * as esbuild from "esbuild";

const here = dirname(fileURLToPath(import.meta.url));
const root = resolve(here, "..");
const outdir = join(root, "ptl_widgets", "static");
const watch = process.argv.includes("--watch");
const minify = process.argv.includes("--minify");

const entryPoints = readdirSync(here)
  .filter((f) => f.endsWith(".ts") && !f.endsWith(".d.ts"))
  .sort()
  .map((f) => join(here, f));
if (entryPoints.length === 0) {
  console.error(`build: no js/*.ts entry points found in ${here}`);
  process.exit(1);
}

const options = {
  entryPoints,
  outdir,
  bundle: true,
  format: "esm",
  target: "es2020",
  minify,
  sourcemap: watch ? "inline" : false,
  logLevel: "info",
};

const css = join(here, "lib", "widgets.css");
const copyCss = () => {
  mkdirSync(outdir, { recursive: true });
  copyFileSync(css, join(outdir, "widgets.css"));
};
copyCss();

if (watch) {
  watchFile(css, () => { copyCss(); console.log("build: widgets.css copied"); });
  const ctx = await esbuild.context(options);
  await ctx.watch();
  console.log(`build: watching ${entryPoints.length} entry points -> ${outdir}`);
} else {
  await esbuild.build(options);
}
