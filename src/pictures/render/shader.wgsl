// facetrace face renderer: lit textured / shaded / colour-mapped surface, wireframe, landmark
// points, and the video frame as a background. World axes are camera style (x right, y down,
// z forward); `clip_from_world` already contains the view and the projection.

struct Globals {
    clip_from_world: mat4x4<f32>,
    // xyz: camera position, world frame.
    eye: vec4<f32>,
    // xyz: unit direction toward the light, world frame.
    light_dir: vec4<f32>,
    // x: surface mode (0 textured, 1 shaded, 2 hidden-line fill, 3 colour map),
    // y: 1 / colour-map maximum, z: landmark point radius in pixels, w: overlay offset (cm).
    params: vec4<f32>,
    // xy: target size in pixels.
    viewport: vec4<f32>,
    surface_color: vec4<f32>,
    wire_color: vec4<f32>,
    point_color: vec4<f32>,
};

@group(0) @binding(0) var<uniform> g: Globals;
@group(0) @binding(1) var frame_tex: texture_2d<f32>;
@group(0) @binding(2) var frame_sampler: sampler;

struct VertexIn {
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) scalar: f32,
};

struct SurfaceOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) world: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) uv: vec2<f32>,
    @location(3) scalar: f32,
};

@vertex
fn vs_surface(v: VertexIn) -> SurfaceOut {
    var o: SurfaceOut;
    o.clip = g.clip_from_world * vec4<f32>(v.position, 1.0);
    o.world = v.position;
    o.normal = v.normal;
    o.uv = v.uv;
    o.scalar = v.scalar;
    return o;
}

// Blue -> cyan -> green -> yellow -> red over t in [0, 1].
fn colour_map(t: f32) -> vec3<f32> {
    let x = clamp(t, 0.0, 1.0) * 4.0;
    let r = clamp(x - 2.0, 0.0, 1.0);
    let gr = clamp(x, 0.0, 1.0) - clamp(x - 3.0, 0.0, 1.0);
    let b = 1.0 - clamp(x - 1.0, 0.0, 1.0);
    return vec3<f32>(r, gr, b);
}

@fragment
fn fs_surface(i: SurfaceOut, @builtin(front_facing) front: bool) -> @location(0) vec4<f32> {
    let tex = textureSample(frame_tex, frame_sampler, i.uv).rgb;
    var n = normalize(i.normal);
    if !front {
        n = -n;
    }
    let l = g.light_dir.xyz;
    let diffuse = max(dot(n, l), 0.0);
    let view = normalize(g.eye.xyz - i.world);
    let h = normalize(view + l);
    let spec = pow(max(dot(n, h), 0.0), 24.0);
    let mode = u32(g.params.x + 0.5);
    var rgb: vec3<f32>;
    if mode == 0u {
        rgb = tex * (0.55 + 0.45 * diffuse);
    } else if mode == 1u {
        rgb = g.surface_color.rgb * (0.25 + 0.75 * diffuse) + vec3<f32>(0.15 * spec);
    } else if mode == 2u {
        rgb = g.surface_color.rgb;
    } else {
        rgb = colour_map(i.scalar * g.params.y) * (0.4 + 0.6 * diffuse);
    }
    return vec4<f32>(rgb, 1.0);
}

struct FlatOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) corner: vec2<f32>,
};

// Wireframe: the mesh's edges, lifted off the surface along the normal so depth testing keeps
// the visible ones.
@vertex
fn vs_line(v: VertexIn) -> FlatOut {
    var o: FlatOut;
    o.clip = g.clip_from_world * vec4<f32>(v.position + g.params.w * v.normal, 1.0);
    o.corner = vec2<f32>(0.0, 0.0);
    return o;
}

@fragment
fn fs_line(i: FlatOut) -> @location(0) vec4<f32> {
    return g.wire_color;
}

// Landmark points: one screen-aligned disc per instance (the mesh's first 68 vertices).
@vertex
fn vs_point(v: VertexIn, @builtin(vertex_index) k: u32) -> FlatOut {
    var corners = array<vec2<f32>, 6>(
        vec2<f32>(-1.0, -1.0), vec2<f32>(1.0, -1.0), vec2<f32>(1.0, 1.0),
        vec2<f32>(-1.0, -1.0), vec2<f32>(1.0, 1.0), vec2<f32>(-1.0, 1.0),
    );
    let c = corners[k];
    var o: FlatOut;
    var clip = g.clip_from_world * vec4<f32>(v.position + 2.0 * g.params.w * v.normal, 1.0);
    clip = vec4<f32>(clip.xy + c * g.params.z * 2.0 / g.viewport.xy * clip.w, clip.zw);
    o.clip = clip;
    o.corner = c;
    return o;
}

@fragment
fn fs_point(i: FlatOut) -> @location(0) vec4<f32> {
    if dot(i.corner, i.corner) > 1.0 {
        discard;
    }
    return g.point_color;
}

// The video frame behind everything (camera view): one triangle covering the target.
@vertex
fn vs_background(@builtin(vertex_index) k: u32) -> FlatOut {
    let x = f32((k << 1u) & 2u) * 2.0 - 1.0;
    let y = f32(k & 2u) * 2.0 - 1.0;
    var o: FlatOut;
    o.clip = vec4<f32>(x, y, 1.0, 1.0);
    o.corner = vec2<f32>(0.5 * (x + 1.0), 0.5 * (1.0 - y));
    return o;
}

@fragment
fn fs_background(i: FlatOut) -> @location(0) vec4<f32> {
    return vec4<f32>(textureSample(frame_tex, frame_sampler, i.corner).rgb, 1.0);
}
